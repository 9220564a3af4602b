"""The jaxlib CPU deadlock in batched Cholesky, the lowering that avoids it, and the compiler options
of a step that runs many times (kpnerf_jax._xla)."""

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kpnerf_jax import _xla


def test_affected_versions():
  assert not _xla.affected((0, 9, 2))
  assert _xla.affected((0, 10, 0)) and _xla.affected((0, 10, 2)) and _xla.affected((0, 11, 1))
  assert not _xla.affected((0, 11, 2))


@pytest.mark.parametrize("n", [1, 4, 15])
def test_small_cholesky_matches_numpy_and_marks_non_positive_definite_matrices(n):
  rng = np.random.default_rng(n)
  a = rng.normal(size=(5, n, n)).astype(np.float32)
  spd = a @ a.transpose(0, 2, 1) + n * np.eye(n, dtype=np.float32)
  spd[1] += np.triu(rng.normal(size=(n, n)), 1).astype(np.float32)  # the upper triangle is not read
  want = np.linalg.cholesky(np.tril(spd) + np.tril(spd, -1).transpose(0, 2, 1))
  got = np.asarray(jax.jit(_xla.small_cholesky)(jnp.asarray(spd)))
  np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5)
  bad = spd.copy()
  bad[2, n - 1, n - 1] = -1.0 - np.sum(want[2, n - 1] ** 2)  # last pivot negative
  out = np.asarray(_xla.small_cholesky(jnp.asarray(bad)))
  assert np.isnan(out[2]).all() and np.isfinite(out[[0, 1, 3, 4]]).all()


def test_batched_cholesky_on_the_cpu_uses_the_small_lowering_where_jaxlib_is_affected():
  x = jnp.eye(3)[None].repeat(4, axis=0) * 4.0
  hlo = jax.jit(jnp.linalg.cholesky).lower(x).as_text()
  single = jax.jit(jnp.linalg.cholesky).lower(x[0]).as_text()
  assert ("potrf" not in hlo) == _xla.affected()  # the LAPACK custom call is gone from a batch
  assert "potrf" in single  # one matrix keeps LAPACK


# Eight independent batched Cholesky factorisations in one program: on 2 cores and jaxlib 0.10 the
# LAPACK lowering of this never returns (each kernel blocks a pool thread waiting for its pieces;
# with KPNERF_JAX_CPU_LAPACK=1 it hung 16 of 16 runs, two hung 5 of 20).
PROGRAM = textwrap.dedent("""
    import jax, jax.numpy as jnp
    import kpnerf_jax
    B, n = 2048, 15
    def spd(k):
      a = jax.random.normal(k, (B, n, n))
      return a @ jnp.swapaxes(a, -1, -2) + n * jnp.eye(n)
    f = jax.jit(lambda xs: sum(jnp.linalg.cholesky(x).sum() for x in xs))
    xs = [spd(jax.random.PRNGKey(i)) for i in range(8)]
    for _ in range(10):
      f(xs).block_until_ready()
    print("done")
""")


@pytest.mark.slow
def test_concurrent_batched_cholesky_after_importing_kpnerf_jax_does_not_deadlock():
  try:
    out = subprocess.run(
      [sys.executable, "-c", PROGRAM], capture_output=True, text=True, timeout=120
    )
  except subprocess.TimeoutExpired:
    pytest.fail("eight batched Cholesky kernels deadlocked (no result in 120 s)")
  assert out.returncode == 0, out.stderr[-2000:]
  assert out.stdout.strip() == "done"


def test_step_options_restore_xla_default_only_where_xla_flags_lower_it(monkeypatch):
  """The VAE step's compiler options: XLA's default level back where XLA_FLAGS asks for less (the
  last occurrence counts, as in XLA's own parsing), nothing where it is unset or not lower; and a
  program compiled with them computes the same numbers (to float rounding)."""
  flag = "--xla_backend_optimization_level"
  for flags, want in [
    ("", {}),
    (f"--xla_cpu_use_fusion_emitters=false {flag}=0", {flag[2:]: 3}),
    (f"{flag}=0 {flag}=3", {}),
    (f"{flag}=3 {flag}=1", {flag[2:]: 3}),
  ]:
    monkeypatch.setenv("XLA_FLAGS", flags)
    assert _xla.step_options() == want, flags
  x = jnp.linspace(-1.0, 1.0, 64).reshape(8, 8)
  f = lambda a: jnp.tanh(a @ a.T).sum(0)
  np.testing.assert_allclose(
    np.asarray(jax.jit(f, compiler_options={flag[2:]: 3})(x)), np.asarray(jax.jit(f)(x)), atol=1e-6
  )
