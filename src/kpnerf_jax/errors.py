"""The one exception type that the CLI turns into a one-line message and exit status 2."""


class KpnerfError(ValueError):
  """Bad input or a broken artefact (dataset, checkpoint), described in one line."""
