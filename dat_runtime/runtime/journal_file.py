"""An append-only file of CRC-framed records: the framing of the monitor's journal
(:mod:`.journal`) and of each agent's (:mod:`.agent_journal`).

Little-endian::

    header   4 bytes  b"DATJ", u8 version (1), 3 zero bytes,
             32 bytes SHA-256 naming what the file belongs to (its owner's ``digest``)
    records  u32 length L of the payload, u32 CRC-32 of the next 8 + L bytes,
             u32 agent id, u32 flags, then the payload (L bytes)

A record with agent id ``START`` marks a start of the process that writes the file.  Records are
appended whole with ``write(2)`` on an ``O_APPEND`` descriptor; data handed to the kernel survives
the process being killed.  A crash during a write can leave a torn last record: it fails its
length or CRC check, and the file is cut back to the last whole record when it is opened again.
:meth:`Journal.sync` (``fsync``) makes it survive the machine too.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from dat_runtime.errors import ConfigError

__all__ = ["START", "Frame", "Record", "Journal", "read"]

START = 0xFFFFFFFF  # agent id of a start marker
_MAGIC = b"DATJ"
_VERSION = 1
_HEADER = struct.Struct("<4sB3x32s")
_FRAME = struct.Struct("<II")  # length, crc
_META = struct.Struct("<II")  # agent, flags


@dataclass(frozen=True)
class Record:
    agent: int
    flags: int
    payload: bytes


def read(path: Path, digest: bytes) -> list[Record]:
    """The whole records of the journal at ``path``, read only (a torn tail is left as it is);
    raises ConfigError as :class:`Journal` does."""
    return _scan(path, digest)[0]


def _scan(path: Path, digest: bytes) -> tuple[list[Record], int]:
    """The whole records, and the offset just past the last one."""
    data = path.read_bytes()
    if len(data) < _HEADER.size:
        raise ConfigError(f"{path}: too short to be a dat-runtime journal")
    magic, version, got = _HEADER.unpack_from(data)
    if magic != _MAGIC or version != _VERSION:
        raise ConfigError(f"{path}: not a dat-runtime journal (version {_VERSION})")
    if got != digest:
        raise ConfigError(f"{path}: the journal is of a run with another config")
    records = []
    at = _HEADER.size
    while at + _FRAME.size + _META.size <= len(data):
        length, crc = _FRAME.unpack_from(data, at)
        body = data[at + _FRAME.size : at + _FRAME.size + _META.size + length]
        if len(body) != _META.size + length or zlib.crc32(body) != crc:
            break
        agent, flags = _META.unpack_from(body)
        records.append(Record(agent, flags, body[_META.size :]))
        at += _FRAME.size + len(body)
    return records, at


class Frame:
    """One record's bytes, made once and rewritten in place: for a writer that appends a record
    of the same agent, flags and payload size again and again (:meth:`Journal.append_frame`).
    ``payload`` is a writable view of the payload's bytes."""

    def __init__(self, agent: int, flags: int, size: int) -> None:
        self.buf = bytearray(_FRAME.size + _META.size + size)
        _META.pack_into(self.buf, _FRAME.size, agent, flags)
        self.payload = memoryview(self.buf)[_FRAME.size + _META.size :]
        self._body = memoryview(self.buf)[_FRAME.size :]
        self._size = size

    def seal(self) -> memoryview:
        """The record's bytes with the length and CRC of what the payload holds now."""
        _FRAME.pack_into(self.buf, 0, self._size, zlib.crc32(self._body))
        return memoryview(self.buf)


class Journal:
    """Open (``resume=True``: reopen and keep) or create (``resume=False``: start afresh) the
    journal at ``path`` for the run whose config has SHA-256 ``digest``.

    Raises ConfigError if ``resume`` finds a journal of another run (another ``digest``) or not a
    journal at all.
    """

    def __init__(self, path: Path, digest: bytes, *, resume: bool) -> None:
        self.path = path
        self._records: list[Record] = []
        self.cut_bytes = 0  # a torn tail cut off on reopening
        self._dirty = False
        if resume and path.exists():
            good = self._read(path, digest)
            size = path.stat().st_size
            if good < size:
                self.cut_bytes = size - good
                os.truncate(path, good)
        else:
            with open(path, "wb") as f:
                f.write(_HEADER.pack(_MAGIC, _VERSION, digest))
                f.flush()
                os.fsync(f.fileno())
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)

    def _read(self, path: Path, digest: bytes) -> int:
        """Load the whole records; return the offset just past the last one."""
        self._records, good = _scan(path, digest)
        return good

    def records(self) -> Iterator[Record]:
        """The records found when the journal was reopened, in order."""
        return iter(self._records)

    def append(self, records: list[Record]) -> None:
        """Append ``records``, each whole, in one write."""
        if not records:
            return
        parts = []
        for rec in records:
            body = _META.pack(rec.agent, rec.flags) + rec.payload
            parts.append(_FRAME.pack(len(rec.payload), zlib.crc32(body)) + body)
        buf = memoryview(b"".join(parts))
        while buf:
            buf = buf[os.write(self._fd, buf) :]
        self._dirty = True

    def append_one(self, agent: int, flags: int, payload: bytes) -> None:
        """Append one record (``append`` of one :class:`Record`, without building it)."""
        body = _META.pack(agent, flags) + payload
        buf = _FRAME.pack(len(payload), zlib.crc32(body)) + body
        while buf:
            buf = buf[os.write(self._fd, buf) :]
        self._dirty = True

    def append_frame(self, frame: Frame) -> None:
        """Append ``frame`` as one record (its payload as it is now)."""
        buf = frame.seal()
        while buf:
            buf = buf[os.write(self._fd, buf) :]
        self._dirty = True

    def sync(self) -> None:
        """fsync what was appended since the last sync."""
        if self._dirty:
            os.fsync(self._fd)
            self._dirty = False

    def close(self) -> None:
        if self._fd >= 0:
            self.sync()
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
