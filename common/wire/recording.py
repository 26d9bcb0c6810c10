"""Recording file (DESIGN §6): a stream of msgpack objects, a header map
``{"format": "fusepose-recording", "version": 1, "created": t, "meta": {...}}``
then records ``[key, t_recv, payload]``, payload the message bytes as published.

Durability: the writer only appends, and by default flushes after every
record, so a process killed at any moment leaves every finished record in
the operating system's hands and at worst a truncated last record, which the
reader accepts (and reports in ``.truncated``).  ``fsync=True`` also syncs
the disk at each flush, so records survive a power cut; it costs a disk
round trip per flush and is off by default.

Reading is incremental (``msgpack.Unpacker`` over the file): a recording of
thousands of depth frames never sits in memory whole.
"""
from __future__ import annotations

import itertools
import math
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np

from common.wire import schema

FORMAT = "fusepose-recording"
VERSION = 1
MAX_OBJECT_BYTES = 64 << 20   # a 4096×4096 u16 depth frame is 32 MiB
_READ_SIZE = 1 << 20


class RecordingError(ValueError):
    """A file that is not a (readable) recording, or a bad argument to the writer."""


def _plain(obj):
    """msgpack fallback for numpy values in ``meta`` (e.g. camera_from_world)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot store a {type(obj).__name__} in a recording")


class RecordingWriter:
    """Append records to a new recording file (an existing file is replaced).

    ``write`` may be called from several threads (one per subscription)."""

    def __init__(self, path: str | os.PathLike, meta: dict, *, flush_every: int = 1,
                 fsync: bool = False, created: float | None = None):
        if not isinstance(meta, dict):
            raise RecordingError(f"meta must be a dict, got {type(meta).__name__}")
        if not isinstance(flush_every, int) or flush_every < 1:
            raise RecordingError(f"flush_every must be an integer >= 1, got {flush_every!r}")
        self.path = Path(path)
        self._packer = msgpack.Packer(use_bin_type=True, default=_plain)
        header = {"format": FORMAT, "version": VERSION,
                  "created": time.time() if created is None else float(created), "meta": meta}
        try:
            packed = self._packer.pack(header)
        except (TypeError, ValueError, OverflowError) as exc:
            raise RecordingError(f"{self.path}: meta cannot be stored ({exc})") from None
        self._flush_every = flush_every
        self._fsync = fsync
        self._lock = threading.Lock()
        self.records = 0
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create ({exc.strerror})") from None
        self._file.write(packed)
        self._flush()

    def write(self, key: str, t_recv: float, payload: bytes) -> None:
        if not isinstance(key, str) or not key:
            raise RecordingError(f"record key must be a non-empty string, got {key!r}")
        if isinstance(t_recv, bool) or not isinstance(t_recv, (int, float, np.integer, np.floating)) \
                or not math.isfinite(t_recv):
            raise RecordingError(f"t_recv must be a finite number, got {t_recv!r}")
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise RecordingError(f"payload must be bytes, got {type(payload).__name__}")
        with self._lock:
            if self._file.closed:
                raise RecordingError(f"{self.path}: writer is closed")
            self._file.write(self._packer.pack([key, float(t_recv), payload]))
            self.records += 1
            if self.records % self._flush_every == 0:
                self._flush()

    def _flush(self) -> None:
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._flush()
                self._file.close()

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class RecordingReader:
    """Header at construction; iterate for ``(key, t_recv, payload)``.

    Each iteration reads the file afresh; ``truncated`` tells, after one,
    whether the file ended inside a record (that record is skipped)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.truncated = False
        self.header = self._read_header()

    @property
    def meta(self) -> dict:
        return self.header["meta"]

    def _error(self, offset: int, index: int, what: str) -> RecordingError:
        where = "header" if index < 0 else f"record {index}"
        return RecordingError(f"{self.path}: {where} at byte {offset}: {what}")

    def _objects(self) -> Iterator[tuple[int, object]]:
        """(byte offset, object) for every complete object in the file."""
        try:
            f = open(self.path, "rb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot open ({exc.strerror})") from None
        with f:
            unpacker = msgpack.Unpacker(f, raw=False, strict_map_key=False,
                                        read_size=_READ_SIZE, max_buffer_size=MAX_OBJECT_BYTES)
            for index in itertools.count(-1):
                offset = unpacker.tell()
                try:
                    obj = unpacker.unpack()
                except msgpack.OutOfData:
                    self.truncated = f.tell() > offset
                    return
                except msgpack.BufferFull:
                    raise self._error(offset, index, f"object larger than {MAX_OBJECT_BYTES} bytes") from None
                # The parser's own errors (bad format, bad UTF-8, unhashable keys).
                except (ValueError, TypeError, msgpack.UnpackException) as exc:
                    raise self._error(offset, index, f"not msgpack ({exc})") from None
                yield offset, obj

    def _read_header(self) -> dict:
        objects = self._objects()
        first = next(objects, None)
        objects.close()
        if first is None:
            what = "truncated header" if self.truncated else "empty file"
            raise RecordingError(f"{self.path}: {what}, not a fusepose recording")
        offset, header = first
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise self._error(offset, -1, "no fusepose-recording header: not a recording")
        version = header.get("version")
        if type(version) is not int or version != VERSION:
            raise self._error(offset, -1, f"unsupported recording version {version!r}")
        if not isinstance(header.get("meta"), dict):
            raise self._error(offset, -1, "header has no meta map")
        created = header.get("created")
        if isinstance(created, bool) or not isinstance(created, (int, float)):
            raise self._error(offset, -1, "header has no created time")
        return header

    def __iter__(self) -> Iterator[tuple[str, float, bytes]]:
        self.truncated = False
        objects = self._objects()
        next(objects, None)  # the header, checked at construction
        for index, (offset, record) in enumerate(objects):
            if not _is_record(record):
                raise self._error(offset, index, "not [key, t_recv, payload]")
            yield record[0], float(record[1]), record[2]

    # The reader holds no open file between iterations; ``with`` is accepted
    # so that callers need not know that.
    def __enter__(self) -> "RecordingReader":
        return self

    def __exit__(self, *exc) -> None:
        pass


def _is_record(obj) -> bool:
    return (isinstance(obj, list) and len(obj) == 3 and isinstance(obj[0], str)
            and not isinstance(obj[1], bool) and isinstance(obj[1], (int, float))
            and math.isfinite(obj[1]) and isinstance(obj[2], bytes))


def open_recording(path: str | os.PathLike) -> RecordingReader:
    return RecordingReader(path)


def _under(key: str, prefix: str) -> bool:
    """Key-space prefix: "a/b" covers "a/b" and "a/b/c", not "a/bc"."""
    prefix = prefix.rstrip("/")
    return key == prefix or key.startswith(prefix + "/")


def read_messages(path: str | os.PathLike, key_prefix: str | None = None,
                  counters: schema.RejectCounter | None = None,
                  ) -> Iterator[tuple[str, float, schema.Message]]:
    """``(key, t_recv, message)`` for records under ``key_prefix`` whose payload
    validates; the others are skipped (and counted in ``counters``)."""
    for key, t_recv, payload in RecordingReader(path):
        if key_prefix is not None and not _under(key, key_prefix):
            continue
        try:
            msg = schema.decode(payload, counters, key=key)
        except schema.SchemaError:
            continue
        yield key, t_recv, msg
