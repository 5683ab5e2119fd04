"""The one place where Zenoh's errors become the project's (:mod:`dat_runtime.errors`).

Zenoh raises a single exception type, ``zenoh.ZError``, whatever went wrong; what it means for
dat-runtime depends on the call that raised it.  So callers never catch ``zenoh.ZError``
themselves: they name the meaning of the call, with one of

- :func:`zenoh_errors` ``(into, context)``: a ``ZError`` inside becomes ``into(f"{context}: {e}")``
  (``ConfigError`` for a config Zenoh refuses, ``TransportError`` for a session or an entity that
  cannot be opened or declared), raised without the Zenoh traceback;
- :func:`session_gone` ``()``: a ``ZError`` inside means the session (or the peer a reply was for)
  is already gone, so there is nothing left to do: it is dropped;
- :func:`undeclare` ``(*entities)``: undeclare each, under :func:`session_gone`.

:data:`ZENOH_ERRORS` is the table of what is mapped: the lower layer's exception types.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import zenoh

from dat_runtime.errors import DatError

__all__ = ["ZENOH_ERRORS", "session_gone", "undeclare", "zenoh_errors"]

ZENOH_ERRORS: tuple[type[BaseException], ...] = (zenoh.ZError,)
"""What zenoh-python raises for a failed call."""


@contextmanager
def zenoh_errors(into: type[DatError], context: str) -> Iterator[None]:
    """Inside, a Zenoh error becomes ``into(f"{context}: {error}")``."""
    try:
        yield
    except ZENOH_ERRORS as e:
        raise into(f"{context}: {e}") from None


@contextmanager
def session_gone() -> Iterator[None]:
    """Inside, a Zenoh error means the session, or the peer, is gone: nothing left to do."""
    try:
        yield
    except ZENOH_ERRORS:
        pass


def undeclare(*entities: Any) -> None:
    """Undeclare every entity given (subscribers, publishers, queryables, tokens; None is
    skipped), each on its own: one whose session is already closed has nothing left to release."""
    for entity in entities:
        if entity is not None:
            with session_gone():
                entity.undeclare()
