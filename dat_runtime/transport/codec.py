"""Wire format of dat-runtime payloads: a 40-byte little-endian header plus float64 values.

The layout is documented for other implementations in ``docs/wire-format.md``; in short::

    offset size type     field
     0     4    bytes    magic  b"DATR"
     4     1    u8       format version (1)
     5     1    u8       kind: 1 prediction, 2 telemetry, 3 measurement, 4 ack
     6     2    u16      flags (0; reserved)
     8     4    u32      agent id of the sender
    12     4    u32      n, number of stages of the run
    16     8    u64      run id (first 8 bytes of BLAKE2b-64 of the UTF-8 run name, little-endian)
    24     8    u64      step m
    32     4    u32      count, number of float64 values that follow
    36     4    u32      reserved (0)
    40     8*count f64   values, little-endian IEEE 754

A prediction carries ``count == n`` values x̂_i^p(m+τ|m), p = 1..n; a measurement carries one value
z_i(m); an ack carries one value, b: the monitor holds the agent's steps b … step − 1, the newest
run of consecutive steps it holds (b = 0: from step 0 on); a telemetry payload carries ``count``
values whose meaning the runtime's telemetry schema defines (NaN allowed there, meaning
"unknown").  :func:`decode` validates every field and raises :class:`CodecError` on the first
problem; it never returns a partially valid message.
"""

from __future__ import annotations

import enum
import hashlib
import struct
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dat_runtime.errors import CodecError

__all__ = [
    "MAGIC",
    "VERSION",
    "HEADER_SIZE",
    "HEADER_DTYPE",
    "MAX_COUNT",
    "Kind",
    "Message",
    "run_id",
    "encode",
    "encode_prediction",
    "decode",
    "decode_prediction",
    "decode_predictions",
    "payload_size",
]

MAGIC = b"DATR"
VERSION = 1
MAX_COUNT = 1 << 24  # refuse to build or accept more than 16 Mi values (128 MiB) in one payload
_HEADER = struct.Struct("<4sBBHIIQQII")
HEADER_SIZE = _HEADER.size  # 40
HEADER_DTYPE = np.dtype(
    [
        ("magic", "S4"),
        ("version", "u1"),
        ("kind", "u1"),
        ("flags", "<u2"),
        ("agent", "<u4"),
        ("n", "<u4"),
        ("run", "<u8"),
        ("step", "<u8"),
        ("count", "<u4"),
        ("reserved", "<u4"),
    ]
)
"""The header's fields as a numpy dtype (the layout of ``_HEADER``): to read or build the headers
of many payloads at once."""
assert HEADER_DTYPE.itemsize == HEADER_SIZE
_U64 = 2**64
_F8 = np.dtype("<f8")


class Kind(enum.IntEnum):
    """Message kinds; the numbers are part of the wire format."""

    PREDICTION = 1
    TELEMETRY = 2
    MEASUREMENT = 3
    ACK = 4


_KINDS = {k.value: k for k in Kind}


class Message(NamedTuple):
    """A decoded, validated payload.  ``values`` is a read-only view of the payload bytes."""

    kind: Kind
    run_id: int
    agent: int
    step: int
    n: int
    values: NDArray[np.float64]


def run_id(run: str) -> int:
    """u64 run id of a run name: BLAKE2b (8-byte digest) of its UTF-8, read little-endian."""
    return int.from_bytes(hashlib.blake2b(run.encode("utf-8"), digest_size=8).digest(), "little")


def payload_size(count: int) -> int:
    """Size in bytes of a payload carrying ``count`` float64 values."""
    return HEADER_SIZE + 8 * count


def encode(kind: Kind, run: int, agent: int, step: int, n: int, values: ArrayLike) -> bytes:
    """Encode one payload.  ``values`` is flattened to little-endian float64.

    Raises CodecError if a header field does not fit its type.  Values are not checked for
    finiteness here: the receiver rejects non-finite payloads (validation happens at the edge
    where untrusted data enters).
    """
    body = np.ascontiguousarray(values, dtype=_F8).reshape(-1)
    count = body.shape[0]
    if not (0 <= agent < 2**32 and 0 <= n < 2**32 and 0 <= run < _U64 and 0 <= step < _U64):
        raise CodecError(f"header field out of range: agent={agent} n={n} run_id={run} step={step}")
    if count > MAX_COUNT:
        raise CodecError(f"{count} values exceed the limit of {MAX_COUNT}")
    try:
        kind = Kind(kind)
    except ValueError:
        raise CodecError(f"unknown message kind {kind!r}") from None
    return _HEADER.pack(MAGIC, VERSION, kind, 0, agent, n, run, step, count, 0) + body.tobytes()


def encode_prediction(run: int, agent: int, step: int, predicted: ArrayLike) -> bytes:
    """Encode x̂_i^p(m+τ|m), p = 1..n, as a prediction (n is the length of ``predicted``)."""
    body = np.ascontiguousarray(predicted, dtype=_F8)
    if body.ndim != 1:
        raise CodecError(f"a prediction is a 1-D array of n stages, got shape {body.shape}")
    return encode(Kind.PREDICTION, run, agent, step, body.shape[0], body)


def decode(
    payload: bytes | bytearray | memoryview,
    *,
    kind: Kind,
    run: int,
    sender: int,
    step: int,
    window: int,
    n: int | None = None,
) -> Message:
    """Decode and validate one payload, or raise CodecError.

    Checks, in order: length at least the header, magic, version, kind, flags and reserved fields
    zero, total length equal to header + 8·count, run id, sender id equal to ``sender`` (the id in
    the key the payload arrived on), ``n`` (if given), count (``n`` for a prediction, 1 for a
    measurement), step in ``[step - window, step + window]``, all values finite (telemetry may
    carry NaN, meaning "unknown", but not ±inf).
    """
    size = len(payload)
    if size < HEADER_SIZE:
        raise CodecError(f"payload of {size} bytes is shorter than the {HEADER_SIZE}-byte header")
    magic, version, got_kind, flags, agent, got_n, got_run, got_step, count, reserved = (
        _HEADER.unpack_from(payload)
    )
    if magic != MAGIC:
        raise CodecError(f"bad magic {magic!r}")
    if version != VERSION:
        raise CodecError(f"unsupported format version {version} (this decoder reads {VERSION})")
    if got_kind != kind:
        raise CodecError(f"message kind {got_kind}, expected {int(kind)}")
    if flags or reserved:
        raise CodecError(f"reserved fields not zero (flags={flags}, reserved={reserved})")
    if size != HEADER_SIZE + 8 * count:
        raise CodecError(f"payload of {size} bytes, header announces {count} values")
    if got_run != run:
        raise CodecError(f"run id {got_run:#018x}, expected {run:#018x}")
    if agent != sender:
        raise CodecError(f"sender id {agent} does not match the key's agent id {sender}")
    if n is not None and got_n != n:
        raise CodecError(f"n = {got_n} stages, expected {n}")
    if kind == Kind.PREDICTION and count != got_n:
        raise CodecError(f"prediction with {count} values for n = {got_n} stages")
    if kind == Kind.MEASUREMENT and count != 1:
        raise CodecError(f"measurement with {count} values, expected 1")
    if kind == Kind.ACK and count != 1:
        raise CodecError(f"ack with {count} values, expected 1")
    if not step - window <= got_step <= step + window:
        raise CodecError(f"step {got_step} outside the window [{step - window}, {step + window}]")
    values = np.frombuffer(payload, dtype=_F8, count=count, offset=HEADER_SIZE)
    if kind == Kind.TELEMETRY:
        if np.isinf(values).any():  # NaN is allowed: "unknown" in the telemetry schema
            raise CodecError("infinite value in telemetry payload")
    elif not np.isfinite(values).all():
        raise CodecError("non-finite value in payload")
    if values.flags.writeable:  # bytearray / writable memoryview input: hand out a read-only view
        values = values.view()
        values.flags.writeable = False
    return Message(_KINDS[got_kind], got_run, agent, got_step, got_n, values)


def decode_prediction(
    payload: bytes | bytearray | memoryview,
    *,
    run: int,
    sender: int,
    step: int,
    window: int,
    n: int,
) -> Message:
    """:func:`decode` for a prediction of a run with ``n`` stages."""
    return decode(
        payload, kind=Kind.PREDICTION, run=run, sender=sender, step=step, window=window, n=n
    )


def decode_predictions(
    payloads: Sequence[bytes],
    senders: Sequence[int],
    *,
    run: int,
    step: int,
    window: int,
    n: int,
) -> tuple[list[bool], list[int], NDArray[np.float64]]:
    """:func:`decode_prediction` of many payloads at once, payload r having arrived on agent
    ``senders[r]``'s key: returns ``ok`` (whether it accepts payload r), ``steps`` and ``values``
    (R, n), read-only; ``steps[r]`` and ``values[r]`` mean something only where ``ok[r]``.

    The same checks in one numpy pass over the payloads as rows of 8-byte words: header words 0
    (magic, version, kind, flags), 1 (sender, n), 2 (run id) and 4 (count, reserved) equal to a
    well-formed prediction's, word 3 (the step) within the window, the n values finite; a payload
    of another length is refused whatever it holds."""
    if not all(0 <= j < 2**32 for j in senders):
        raise CodecError("a sender id does not fit the header's 32 bits")
    words = HEADER_SIZE // 8 + n
    size = 8 * words
    fit = [len(p) == size for p in payloads]
    blank = bytes(size)  # fails the magic: keeps the rows in the payloads' order
    joined = b"".join([p if f else blank for p, f in zip(payloads, fit, strict=True)])
    w = np.frombuffer(joined, dtype="<u8").reshape(len(payloads), words)
    t = np.frombuffer(_HEADER.pack(MAGIC, VERSION, Kind.PREDICTION, 0, 0, n, run, 0, n, 0), "<u8")
    got = w[:, 3]
    ok = (
        (w[:, 0] == t[0])
        & (w[:, 2] == t[2])
        & (w[:, 4] == t[4])
        & (w[:, 1] == (np.asarray(senders, dtype=np.uint64) | t[1]))
        & (got >= np.uint64(max(step - window, 0)))
        & (got <= np.uint64(min(step + window, _U64 - 1)))
    )
    values = w[:, HEADER_SIZE // 8 :].view(_F8)
    ok &= np.isfinite(values).all(axis=1)
    ok &= np.asarray(fit, dtype=bool)
    return ok.tolist(), got.tolist(), values
