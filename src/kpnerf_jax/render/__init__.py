"""The paper's rendering equations (2)-(5) as small pure functions."""
