"""dat-runtime: robust distributed average tracking, simulated and networked.

The Python API (docs/python-api.md): :func:`load_config`, :func:`theory`, :func:`simulate`,
:func:`sweep`, and :func:`read_summary`, :func:`read_trace`, :func:`read_sweep` for results
directories; they live in :mod:`dat_runtime.api` and are imported on first use, so an agent
process that imports the package loads none of them.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "load_config",
    "theory",
    "simulate",
    "sweep",
    "read_summary",
    "read_trace",
    "read_sweep",
    "Simulation",
    "TheoryReport",
]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from dat_runtime import api

        return getattr(api, name)
    # read on first use: importlib.metadata costs an agent process 2–3 MB it never needs
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            return version("dat-runtime")
        except PackageNotFoundError:  # running from a source tree that is not installed
            return "0.0.0+unknown"
    raise AttributeError(f"module 'dat_runtime' has no attribute {name!r}")
