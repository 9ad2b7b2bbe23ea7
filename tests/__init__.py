"""Test suite of the algos/ scripts (a package, so that `tests.nan_env` is importable as an env module)."""
