"""The exception tree.  Everything dat-runtime raises on purpose derives from :class:`DatError`.

DatError
├── ConfigError      bad configuration or command-line input (the CLI exits 2)
├── CodecError       a payload that fails validation (counted and discarded by transports)
└── TransportError   a transport that cannot be opened or used

Errors of the libraries below are mapped into this tree where they are called: Zenoh's in one place,
:mod:`dat_runtime.transport.zenoh_errors`.
"""

from __future__ import annotations


class DatError(Exception):
    """Base of every error dat-runtime raises on purpose."""


class ConfigError(DatError):
    """Invalid configuration; the message names the field and the reason."""


class CodecError(DatError):
    """A payload that does not decode or does not validate."""


class TransportError(DatError):
    """A transport that cannot be opened, or a peer that cannot be reached."""
