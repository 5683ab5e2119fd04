"""dat-runtime: robust distributed average tracking, simulated and networked."""

from __future__ import annotations


def __getattr__(name: str) -> str:
    # read on first use: importlib.metadata costs an agent process 2–3 MB it never needs
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("dat-runtime")
        except PackageNotFoundError:  # running from a source tree that is not installed
            return "0.0.0+unknown"
    raise AttributeError(f"module 'dat_runtime' has no attribute {name!r}")
