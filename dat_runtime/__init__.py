"""dat-runtime: robust distributed average tracking, simulated and networked."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("dat-runtime")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
