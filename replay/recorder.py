"""MCAP recorder for JSON messages: the flight's black box.

Every channel carries JSON messages (`message_encoding="json"`) described by a
JSON schema (`schema encoding "jsonschema"`), one schema per message type.

Survives a kill. MCAP keeps messages in chunks and a chunk only reaches the file
when it is closed, so a killed writer loses its open chunk (and the footer, see
`replay.reader` for reading such a file). The recorder therefore keeps chunks
small (`chunk_size`, uncompressed bytes) and closes the open chunk and hands it
to the operating system at least every `flush_interval_s` of its clock, checked
on every write and, with `background_flush=True`, by a thread as well. After a
SIGKILL of the process every message older than about `flush_interval_s` is in
the file. `fsync=True` also forces each flush to the disk (power loss).

Float encoding (JSON has no NaN or infinity, and replay needs float64 inputs back
bit for bit):

- a finite float is a JSON number written with Python's shortest round-trip
  `repr`, so it reads back to the same float64 (`-0.0` included);
- `+inf` is the string ``"Infinity"``, `-inf` is ``"-Infinity"``;
- the canonical quiet NaN (bits ``0x7ff8000000000000``) is ``"NaN"``; any other NaN
  is ``"NaN:0x"`` followed by its 16 lower-case hex digits of IEEE-754 bits, so
  sign and payload survive;
- a *string* that already looks like one of these spellings, optionally preceded
  by ``~`` characters, is written with one more leading ``~``; decoding strips
  it. Every other string is written unchanged, so every string round-trips too.

`encode_payload` / `decode_payload` implement exactly this; numpy arrays and
scalars are converted to plain lists and numbers on the way in (float32 values
widen exactly to float64; tuples become lists).
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import operator
import os
import re
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from enum import StrEnum
from importlib import metadata as importlib_metadata
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from mcap.writer import CompressionType, IndexType, Writer

__all__ = [
    "FORMAT",
    "MESSAGE_ENCODING",
    "PART_METADATA_NAME",
    "RECORDING_METADATA_NAME",
    "SCHEMA_ENCODING",
    "IfExists",
    "PayloadError",
    "Recorder",
    "RecorderClosedError",
    "RecorderError",
    "RecorderHealth",
    "SchemaConflictError",
    "UnknownTopicError",
    "decode_payload",
    "encode_payload",
    "from_json_value",
    "part_path",
    "to_json_value",
]

_log = logging.getLogger(__name__)

FORMAT = "skein-mcap-json/1"
"""Format tag written in the recording metadata; bump on incompatible change."""

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
RECORDING_METADATA_NAME = "skein.recording"
PART_METADATA_NAME = "skein.part"
"""Metadata of the second and later parts of a rotated recording (part, first and
previous file names)."""

_UINT64_MAX = 2**64 - 1
_CANONICAL_NAN_BITS = 0x7FF8000000000000
_POS_INF = "Infinity"
_NEG_INF = "-Infinity"
_NAN = "NaN"
_NAN_BITS_PREFIX = "NaN:0x"
_RESERVED = re.compile(r"(?:NaN|Infinity|-Infinity|NaN:0x[0-9a-f]{16})")
_ESCAPED = re.compile(r"~+(?:NaN|Infinity|-Infinity|NaN:0x[0-9a-f]{16})")
# Byte strings whose absence from an encoded payload proves that no string in it
# needs decoding (the JSON escape `\u` could spell one of them indirectly).
_DECODE_MARKERS = (b'"NaN', b'"Infinity', b'"-Infinity', b'"~', b"\\u")
_JSON_SEPARATORS = (",", ":")


class RecorderError(RuntimeError):
    """The recorder's state does not allow the operation."""


class RecorderClosedError(RecorderError):
    """A write, registration or flush on a recorder that was already closed."""


class UnknownTopicError(KeyError):
    """A write to a topic that was never registered."""


class SchemaConflictError(ValueError):
    """A schema name or topic registered again with a different definition."""


class PayloadError(ValueError):
    """A message payload or time that cannot be recorded losslessly as JSON."""


# --------------------------------------------------------------------------- float codec


def _encode_float(x: float) -> float | str:
    if math.isfinite(x):
        return float(x)
    if x > 0:
        return _POS_INF
    if x < 0:
        return _NEG_INF
    bits = struct.unpack("<Q", struct.pack("<d", x))[0]
    if bits == _CANONICAL_NAN_BITS:
        return _NAN
    return f"{_NAN_BITS_PREFIX}{bits:016x}"


_RESERVED_FIRST = frozenset("NI-~")


def _encode_str(s: str) -> str:
    if s and s[0] in _RESERVED_FIRST and (_RESERVED.fullmatch(s) or _ESCAPED.fullmatch(s)):
        return "~" + s
    return s


def _decode_str(s: str) -> str | float:
    if not s or s[0] not in _RESERVED_FIRST:
        return s
    if s == _NAN:
        return math.nan
    if s == _POS_INF:
        return math.inf
    if s == _NEG_INF:
        return -math.inf
    if s.startswith(_NAN_BITS_PREFIX) and _RESERVED.fullmatch(s):
        bits = int(s[len(_NAN_BITS_PREFIX) :], 16)
        return float(struct.unpack("<d", struct.pack("<Q", bits))[0])
    if s.startswith("~") and _ESCAPED.fullmatch(s):
        return s[1:]
    return s


class _BadValue(PayloadError):
    """Raised deep in the walk; collects the path on the way out."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason
        self.where: list[str] = []


def _array_to_json(arr: np.ndarray) -> Any:
    kind = arr.dtype.kind
    if kind == "f":
        wide = arr.astype(np.float64, copy=False)
        if bool(np.isfinite(wide).all()):
            return wide.tolist()
        return _to_json(wide.tolist())
    if kind in "iub":
        return arr.tolist()
    if kind in "UO":
        return _to_json(arr.tolist())
    raise _BadValue(f"numpy dtype {arr.dtype} cannot be recorded as JSON")


def _to_json(obj: Any) -> Any:
    t = type(obj)
    if t is float:
        return obj if math.isfinite(obj) else _encode_float(obj)
    if t is str:
        return _encode_str(obj)
    if t is int or t is bool or obj is None:
        return obj
    if t is dict or (t is not list and t is not tuple and isinstance(obj, Mapping)):
        out: dict[str, Any] = {}
        for k, v in obj.items():
            if type(k) is not str:
                raise _BadValue(f"key {k!r} is {type(k).__name__}, JSON keys must be str")
            try:
                out[k] = _to_json(v)
            except _BadValue as e:
                e.where.append(f".{k}")
                raise
        return out
    if t is list or t is tuple:
        try:
            return [_to_json(v) for v in obj]
        except _BadValue as e:
            for i, v in enumerate(obj):  # find the element again, only to name it
                try:
                    _to_json(v)
                except _BadValue:
                    e.where.append(f"[{i}]")
                    break
            raise
    if isinstance(obj, np.ndarray):
        return _array_to_json(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return _encode_float(float(obj))
    if isinstance(obj, str):
        return _encode_str(str(obj))
    if isinstance(obj, bool):
        return bool(obj)
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return _encode_float(float(obj))
    if isinstance(obj, list | tuple):
        return _to_json(list(obj))
    raise _BadValue(f"{t.__name__} cannot be recorded as JSON")


def to_json_value(obj: Any) -> Any:
    """Return `obj` as plain JSON data, encoded as the module docstring says.

    Accepts dicts with string keys, lists, tuples, str, int, float, bool, None, numpy
    arrays and numpy scalars. Raises `PayloadError` naming the offending path otherwise.
    """
    try:
        return _to_json(obj)
    except _BadValue as e:
        path = "".join(reversed(e.where)).lstrip(".") or "payload"
        raise PayloadError(f"{path}: {e.reason}") from None


def from_json_value(obj: Any) -> Any:
    """Undo `to_json_value` on parsed JSON: reserved strings back to floats, escapes off."""
    t = type(obj)
    if t is str:
        return _decode_str(obj)
    if t is dict:
        return {k: from_json_value(v) for k, v in obj.items()}
    if t is list:
        return [from_json_value(v) for v in obj]
    return obj


def encode_payload(payload: Mapping[str, Any]) -> bytes:
    """Encode a message payload (a JSON object) to UTF-8 JSON bytes, losslessly."""
    if not isinstance(payload, Mapping):
        raise PayloadError(f"payload must be a mapping (JSON object), got {type(payload).__name__}")
    value = to_json_value(payload)
    return json.dumps(
        value, allow_nan=False, ensure_ascii=False, separators=_JSON_SEPARATORS
    ).encode("utf-8")


def decode_payload(data: bytes) -> dict[str, Any]:
    """Decode bytes written by `encode_payload` (or any JSON object) to a dict."""
    value = json.loads(data)
    if type(value) is not dict:
        raise PayloadError(f"message is not a JSON object but {type(value).__name__}")
    if any(marker in data for marker in _DECODE_MARKERS):
        decoded: dict[str, Any] = from_json_value(value)
        return decoded
    return value


# --------------------------------------------------------------------------- recorder


def _software_version() -> str:
    try:
        return importlib_metadata.version("skein")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def _mcap_version() -> str:
    try:
        return importlib_metadata.version("mcap")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def _compression(name: str) -> CompressionType:
    """Map a compression name to mcap's enum; `auto` picks the best codec importable."""
    if name == "auto":
        for candidate in ("zstd", "lz4"):
            if _codec_available(candidate):
                return _compression(candidate)
        return CompressionType.NONE
    table = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if name not in table:
        raise ValueError(f"compression must be one of auto, zstd, lz4, none; got {name!r}")
    if name != "none" and not _codec_available(name):
        raise ValueError(f"compression {name!r} is not available: its module is not installed")
    return table[name]


def _codec_available(name: str) -> bool:
    module = {"zstd": "zstandard", "lz4": "lz4.frame"}[name]
    try:
        __import__(module)
    except ImportError:
        return False
    return True


def _time_ns(value: Any, what: str) -> int:
    if isinstance(value, bool | np.bool_):
        raise PayloadError(f"{what} must be an integer number of nanoseconds, got {value!r}")
    try:
        t = operator.index(value)
    except TypeError:
        raise PayloadError(
            f"{what} must be an integer number of nanoseconds, got {type(value).__name__}"
        ) from None
    if not 0 <= t <= _UINT64_MAX:
        raise PayloadError(f"{what} must be in [0, 2**64), got {t}")
    return t


def _schema_bytes(schema: Mapping[str, Any] | bytes | str) -> bytes:
    if isinstance(schema, bytes | str):
        data = schema.encode("utf-8") if isinstance(schema, str) else bytes(schema)
        try:
            parsed = json.loads(data)
        except ValueError as e:
            raise SchemaConflictError(f"schema is not valid JSON: {e}") from None
        if type(parsed) is not dict:
            raise SchemaConflictError("a JSON schema must be a JSON object")
        return data
    if not isinstance(schema, Mapping):
        raise SchemaConflictError(f"schema must be a mapping, bytes or str, not {type(schema)}")
    return json.dumps(schema, allow_nan=False, ensure_ascii=False).encode("utf-8")


class IfExists(StrEnum):
    """What a new recording does when its file already exists."""

    ERROR = "error"
    """Raise `FileExistsError`."""
    NEW_NAME = "new_name"
    """Write to the first free ``<stem>-<n><suffix>`` beside it (n = 1, 2, ...)."""
    OVERWRITE = "overwrite"
    """Replace it (an explicit output of an offline run, never an agent's recording)."""


@dataclass(frozen=True)
class RecorderHealth:
    """How well the recording keeps up with the disk."""

    write_errors: int
    """Failed attempts to hand bytes to the operating system (each one is retried)."""
    last_error: str | None
    """The latest failure's errno name (``ENOSPC``, ``EIO``, ...); None if none yet."""
    unwritten_bytes: int
    """Bytes accepted and held in memory because the file refused them; retried."""
    dropped_messages: int
    """Messages refused because `unwritten_bytes` reached the recorder's cap."""
    parts: int
    """Files written so far (1 + the rotations)."""

    @property
    def degraded(self) -> bool:
        """Some bytes wait for the disk, or some messages were lost."""
        return self.unwritten_bytes > 0 or self.dropped_messages > 0


def _errno_name(exc: OSError) -> str:
    return errno.errorcode.get(exc.errno or 0, type(exc).__name__)


class _Sink:
    """The file under the MCAP writer: takes every byte, hands them to the OS when it can.

    The writer only ever sees a stream that accepts (bytes wait here in order), so a full
    disk never leaves the MCAP byte stream half written: once the OS takes bytes again
    the file continues exactly where it stopped. Failed attempts are counted and retried
    no sooner than `retry_s` later.
    """

    def __init__(self, fd: int, path: Path, clock: Callable[[], float], retry_s: float) -> None:
        self.fd = fd
        self.path = path
        self._clock = clock
        self._retry_s = retry_s
        self._pending = bytearray()
        self._position = 0
        self._retry_at = -math.inf
        self.errors = 0
        self.last_error: str | None = None

    # The three methods the MCAP writer uses.
    def write(self, data: bytes | bytearray | memoryview) -> int:
        self._pending += data
        self._position += len(data)
        return len(data)

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        self.drain()

    @property
    def pending_bytes(self) -> int:
        return len(self._pending)

    def drain(self, *, force: bool = False) -> bool:
        """Write what is pending; False when some is left (the error is counted)."""
        if not self._pending:
            return True
        if not force and self._clock() < self._retry_at:
            return False
        written = 0
        view = memoryview(self._pending)
        try:
            while written < len(view):
                written += os.write(self.fd, view[written:])
        except OSError as exc:
            self.record_failure(exc)
        finally:
            view.release()
            del self._pending[:written]
        return not self._pending

    def fsync(self) -> None:
        try:
            os.fsync(self.fd)
        except OSError as exc:
            self.record_failure(exc)

    def close(self) -> None:
        try:
            os.close(self.fd)
        except OSError as exc:
            self.record_failure(exc)

    def record_failure(self, exc: OSError) -> None:
        self.errors += 1
        self.last_error = _errno_name(exc)
        self._retry_at = self._clock() + self._retry_s
        if self.errors == 1 or self.errors % 100 == 0:
            _log.warning("recording %s: write failed (%s), %d bytes kept and retried "
                         "(%d failures so far)", self.path, self.last_error,
                         len(self._pending), self.errors)


def _create(path: Path, if_exists: IfExists) -> tuple[int, Path]:
    """Open a new file for writing: the descriptor and the path actually used."""
    flags = os.O_WRONLY | os.O_CREAT | getattr(os, "O_CLOEXEC", 0)
    if if_exists is IfExists.OVERWRITE:
        return os.open(path, flags | os.O_TRUNC, 0o644), path
    try:
        return os.open(path, flags | os.O_EXCL, 0o644), path
    except FileExistsError:
        if if_exists is IfExists.ERROR:
            raise
    for n in range(1, 10_000):
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
        try:
            return os.open(candidate, flags | os.O_EXCL, 0o644), candidate
        except FileExistsError:
            continue
    raise FileExistsError(f"{path}: no free name from -1 to -9999")


def part_path(first: Path, part: int) -> Path:
    """The file of part ``part`` (2, 3, ...) of a rotated recording whose first file is
    ``first``: ``<stem>.part<NNN><suffix>`` beside it."""
    return first.with_name(f"{first.stem}.part{part:03d}{first.suffix}")


class Recorder:
    """Writes JSON messages to an MCAP file, one JSON schema per message type.

    Times are given by the caller (nanoseconds, any epoch the caller documents).
    The recorder's own `clock` (seconds, monotonic) only paces its flushes; inject
    a fake one in tests. Thread-safe: writes may come from several threads.

    Loses nothing it can keep: a write the file refuses (a full disk, an I/O error)
    never raises; the bytes wait in memory, in order, and are retried at least every
    `retry_interval_s` (see :attr:`health`). Only when `max_unwritten_bytes` wait are
    new messages refused, and counted. `close()` never raises either.

    Args:
        path: file to create. What an existing file means is `if_exists`; the
            default is an error: a restarted agent must not wipe the recording of its
            crash (it uses `IfExists.NEW_NAME`). :attr:`path` is the file used.
        chunk_size: close a chunk once its uncompressed size exceeds this many bytes.
        compression: ``"auto"`` (zstd, else lz4, else none), ``"zstd"``, ``"lz4"``, ``"none"``.
        flush_interval_s: close the open chunk and hand the file to the OS when this
            long has passed since the last flush (checked on every write and by the
            background thread); ``None`` disables time-based flushing.
        flush_every_messages: also flush after this many messages since the last flush.
        flush_every_bytes: also flush after this many payload bytes since the last flush.
        fsync: after every flush also `os.fsync` the file (survives power loss, costs
            a disk round trip per flush). A SIGKILL needs only the flush.
        background_flush: run a daemon thread that flushes every `flush_interval_s`
            even when no message arrives, so an idle or stalled writer loses nothing
            older than that.
        metadata: extra MCAP metadata records written at the start, name -> {key: value}.
        clock: monotonic time in seconds; defaults to `time.monotonic`.
        if_exists: see `IfExists`.
        max_file_bytes: rotate: once a file holds this many bytes, finish it (summary
            and footer, a complete MCAP file) and go on in the next part,
            :func:`part_path`. Every part starts with the metadata, the attachments
            and every registered schema and channel, so each one reads on its own.
            ``None``: one file.
        max_unwritten_bytes: cap on the bytes held in memory while the file refuses them.
        retry_interval_s: least time between two attempts after a failed write.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = 64 * 1024,
        compression: str = "auto",
        flush_interval_s: float | None = 0.25,
        flush_every_messages: int | None = None,
        flush_every_bytes: int | None = None,
        fsync: bool = False,
        background_flush: bool = False,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        clock: Callable[[], float] = time.monotonic,
        if_exists: IfExists = IfExists.ERROR,
        max_file_bytes: int | None = None,
        max_unwritten_bytes: int = 32 << 20,
        retry_interval_s: float = 0.5,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1 byte, got {chunk_size}")
        if flush_interval_s is not None and not (
            math.isfinite(flush_interval_s) and flush_interval_s > 0
        ):
            raise ValueError(f"flush_interval_s must be > 0 or None, got {flush_interval_s}")
        if flush_every_messages is not None and flush_every_messages < 1:
            raise ValueError(f"flush_every_messages must be >= 1, got {flush_every_messages}")
        if flush_every_bytes is not None and flush_every_bytes < 1:
            raise ValueError(f"flush_every_bytes must be >= 1, got {flush_every_bytes}")
        if background_flush and flush_interval_s is None:
            raise ValueError("background_flush needs a flush_interval_s")
        if max_file_bytes is not None and max_file_bytes < 1:
            raise ValueError(f"max_file_bytes must be >= 1 or None, got {max_file_bytes}")
        if max_unwritten_bytes < 0:
            raise ValueError(f"max_unwritten_bytes must be >= 0, got {max_unwritten_bytes}")
        if not (math.isfinite(retry_interval_s) and retry_interval_s >= 0):
            raise ValueError(f"retry_interval_s must be >= 0, got {retry_interval_s}")
        self._codec = _compression(compression)
        self._chunk_size = chunk_size
        self._flush_interval_s = flush_interval_s
        self._flush_every_messages = flush_every_messages
        self._flush_every_bytes = flush_every_bytes
        self._fsync = fsync
        self._clock = clock
        self._max_file_bytes = max_file_bytes
        self._max_unwritten = max_unwritten_bytes
        self._retry_s = retry_interval_s
        self._user_metadata = {name: dict(record) for name, record in (metadata or {}).items()}
        self._lock = threading.RLock()
        self._schemas: dict[str, tuple[int, bytes]] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._channel_metadata: dict[str, dict[str, str]] = {}
        self._sequence: dict[int, int] = {}
        self._attachments: list[tuple[int, int, str, str, bytes]] = []
        self._retiring: list[_Sink] = []
        self._closed = False
        self._messages = 0
        self._payload_bytes = 0
        self._pending_messages = 0
        self._pending_bytes = 0
        self._flushes = 0
        self._dropped = 0
        self._errors_done = 0  # write errors of the sinks already closed
        self._last_error: str | None = None
        self._group_depth = 0
        self._part = 1

        fd, self._path = _create(Path(path), if_exists)
        self._first_path = self._path
        self._paths = [self._path]
        try:
            self._start_part(fd, self._path)
        except BaseException:
            os.close(fd)
            raise
        self._last_flush = self._clock()

        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if background_flush:
            self._thread = threading.Thread(
                target=self._flush_loop, name=f"recorder-flush:{self._path.name}", daemon=True
            )
            self._thread.start()

    def _start_part(self, fd: int, path: Path) -> None:
        """A new file on `fd`: header, metadata, attachments, schemas and channels."""
        self._sink = _Sink(fd, path, self._clock, self._retry_s)
        self._writer = Writer(
            self._sink,  # type: ignore[arg-type]  # write/tell/flush is all it needs
            chunk_size=self._chunk_size,
            compression=self._codec,
            index_types=IndexType.ALL,
            repeat_channels=True,
            repeat_schemas=True,
            use_statistics=True,
            use_summary_offsets=True,
            enable_crcs=True,
        )
        version = _software_version()
        self._writer.start(profile="", library=f"skein/{version} mcap-python/{_mcap_version()}")
        self._writer.add_metadata(
            RECORDING_METADATA_NAME,
            {
                "format": FORMAT,
                "software": "skein",
                "software_version": version,
                "python": sys.version.split()[0],
                "mcap": _mcap_version(),
                "compression": self._codec.name.lower(),
                "message_encoding": MESSAGE_ENCODING,
                "schema_encoding": SCHEMA_ENCODING,
                "float_encoding": (
                    "finite: JSON number (repr round trip); +inf 'Infinity', -inf "
                    "'-Infinity', NaN 0x7ff8000000000000 'NaN', other NaN "
                    "'NaN:0x<16 hex bits>'; strings of those forms get one leading '~'"
                ),
            },
        )
        for name, record in self._user_metadata.items():
            self._check_metadata(name, record)
            self._writer.add_metadata(name, record)
        if self._part > 1:
            self._writer.add_metadata(PART_METADATA_NAME, {
                "part": str(self._part), "first_file": self._first_path.name,
                "previous_file": self._paths[-2].name})
        for create_time, log_time, name, media_type, data in self._attachments:
            self._writer.add_attachment(create_time, log_time, name, media_type, data)
        schema_ids: dict[str, int] = {}
        for schema_name, (_, data) in self._schemas.items():
            schema_ids[schema_name] = self._writer.register_schema(
                schema_name, SCHEMA_ENCODING, data)
        channels: dict[str, tuple[int, str]] = {}
        sequence: dict[int, int] = {}
        for topic, (old_id, schema_name) in self._channels.items():
            new_id = self._writer.register_channel(
                topic, MESSAGE_ENCODING, schema_ids[schema_name], self._channel_metadata[topic])
            channels[topic] = (new_id, schema_name)
            sequence[new_id] = self._sequence[old_id]
        self._schemas = {n: (schema_ids[n], d) for n, (_, d) in self._schemas.items()}
        self._channels, self._sequence = channels, sequence
        self._sink.drain(force=True)

    # ------------------------------------------------------------------ properties

    @property
    def path(self) -> Path:
        """The file being written (the latest part once rotated)."""
        return self._path

    @property
    def paths(self) -> tuple[Path, ...]:
        """Every file of this recording so far, first to latest."""
        return tuple(self._paths)

    @property
    def part(self) -> int:
        """The part being written: 1, then 2, 3, ... after each rotation."""
        return self._part

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._messages

    @property
    def payload_bytes(self) -> int:
        """Sum of the encoded payload sizes written so far (before compression)."""
        return self._payload_bytes

    @property
    def flush_count(self) -> int:
        """Flushes done so far (each one closes a chunk if one is open)."""
        return self._flushes

    @property
    def topics(self) -> dict[str, str]:
        """Registered topics and their schema names."""
        return {topic: name for topic, (_, name) in self._channels.items()}

    @property
    def health(self) -> RecorderHealth:
        """Write errors, bytes waiting for the disk, messages lost; see `RecorderHealth`."""
        with self._lock:
            sinks = [*self._retiring, self._sink]
            last = next((s.last_error for s in reversed(sinks) if s.last_error),
                        self._last_error)
            return RecorderHealth(
                write_errors=self._errors_done + sum(s.errors for s in sinks),
                last_error=last,
                unwritten_bytes=sum(s.pending_bytes for s in sinks),
                dropped_messages=self._dropped,
                parts=self._part,
            )

    # ------------------------------------------------------------------ registration

    def register(
        self,
        topic: str,
        schema_name: str,
        schema: Mapping[str, Any] | bytes | str,
        *,
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Declare a topic carrying messages of type `schema_name`; return its channel id.

        A schema name is stored once however many topics use it. Registering the same
        topic again with the same schema is a no-op that returns the same id; a
        different schema under a known name, or a known topic with another type,
        raises `SchemaConflictError`. Bytes or str schemas are stored verbatim.
        """
        if not topic:
            raise SchemaConflictError("topic must be a non-empty string")
        if not schema_name:
            raise SchemaConflictError(f"topic {topic!r}: schema_name must be a non-empty string")
        data = _schema_bytes(schema)
        with self._lock:
            self._check_open()
            known = self._schemas.get(schema_name)
            if known is not None and json.loads(known[1]) != json.loads(data):
                raise SchemaConflictError(
                    f"schema {schema_name!r} is already registered with a different definition"
                )
            if topic in self._channels:
                channel_id, name = self._channels[topic]
                if name != schema_name:
                    raise SchemaConflictError(
                        f"topic {topic!r} is already registered with schema {name!r}, "
                        f"not {schema_name!r}"
                    )
                return channel_id
            if known is None:
                schema_id = self._writer.register_schema(schema_name, SCHEMA_ENCODING, data)
                self._schemas[schema_name] = (schema_id, data)
            else:
                schema_id = known[0]
            channel_metadata = dict(metadata or {})
            channel_id = self._writer.register_channel(
                topic, MESSAGE_ENCODING, schema_id, channel_metadata
            )
            self._channels[topic] = (channel_id, schema_name)
            self._channel_metadata[topic] = channel_metadata
            self._sequence[channel_id] = 0
            return channel_id

    # ------------------------------------------------------------------ writing

    @contextlib.contextmanager
    def group(self) -> Iterator[None]:
        """Writes that must land in the same part (a solve and the inputs it names):
        a due rotation happens on entry, never inside. Holds the recorder's lock."""
        with self._lock:
            if self._group_depth == 0 and not self._closed:
                self._rotate_if_due()
            self._group_depth += 1
            try:
                yield
            finally:
                self._group_depth -= 1

    def write(
        self,
        topic: str,
        log_time_ns: int,
        payload: Mapping[str, Any] | bytes,
        publish_time_ns: int | None = None,
    ) -> None:
        """Record one message on a registered topic.

        `payload` is a mapping (encoded by `encode_payload`) or bytes that are already
        a UTF-8 JSON object (checked, then stored verbatim, e.g. a zenoh sample as
        received). `publish_time_ns` defaults to `log_time_ns`. A file that refuses
        the bytes does not make this raise (see the class docstring).
        """
        log_time = _time_ns(log_time_ns, "log_time_ns")
        publish_time = (
            log_time if publish_time_ns is None else _time_ns(publish_time_ns, "publish_time_ns")
        )
        if isinstance(payload, bytes | bytearray | memoryview):
            data = bytes(payload)
            try:
                parsed = json.loads(data)
            except ValueError as e:
                raise PayloadError(f"topic {topic!r}: bytes payload is not JSON: {e}") from None
            if type(parsed) is not dict:
                raise PayloadError(f"topic {topic!r}: bytes payload is not a JSON object")
        else:
            try:
                data = encode_payload(payload)
            except PayloadError as e:
                raise PayloadError(f"topic {topic!r}: {e}") from None
        with self._lock:
            self._check_open()
            if topic not in self._channels:
                raise UnknownTopicError(f"topic {topic!r} was not registered")
            if self._group_depth == 0:
                self._rotate_if_due()
            if self._unwritten_bytes() >= self._max_unwritten and not self._drain():
                self._dropped += 1
                return
            channel_id = self._channels[topic][0]
            sequence = self._sequence[channel_id]
            self._sequence[channel_id] = (sequence + 1) & 0xFFFFFFFF
            self._writer.add_message(
                channel_id=channel_id,
                log_time=log_time,
                data=data,
                publish_time=publish_time,
                sequence=sequence,
            )
            # A chunk the writer closed by size is now in the sink: pass it on.
            self._drain()
            self._messages += 1
            self._payload_bytes += len(data)
            self._pending_messages += 1
            self._pending_bytes += len(data)
            if self._flush_due():
                self._flush_locked()

    @staticmethod
    def _check_metadata(name: str, record: Mapping[str, str]) -> None:
        for k, v in record.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise PayloadError(f"metadata {name!r}: keys and values must be str ({k!r})")

    def add_metadata(self, name: str, record: Mapping[str, str]) -> None:
        """Write an MCAP metadata record (string keys and values); repeated in every part."""
        data = dict(record)
        self._check_metadata(name, data)
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, data)
            self._user_metadata[name] = data
            self._drain()

    def add_attachment(
        self,
        name: str,
        data: bytes,
        *,
        log_time_ns: int,
        media_type: str = "application/octet-stream",
        create_time_ns: int = 0,
    ) -> None:
        """Write an MCAP attachment (e.g. the scenario file the flight used); repeated in
        every part."""
        log_time = _time_ns(log_time_ns, "log_time_ns")
        create_time = _time_ns(create_time_ns, "create_time_ns")
        with self._lock:
            self._check_open()
            self._writer.add_attachment(create_time, log_time, name, media_type, bytes(data))
            self._attachments.append((create_time, log_time, name, media_type, bytes(data)))
            self._drain()

    def attach_file(
        self,
        path: str | os.PathLike[str],
        *,
        log_time_ns: int,
        name: str | None = None,
        media_type: str | None = None,
    ) -> None:
        """Attach a file's bytes under its file name; media type guessed from the suffix."""
        p = Path(path)
        if media_type is None:
            media_type = {
                ".yaml": "application/yaml",
                ".yml": "application/yaml",
                ".json": "application/json",
                ".txt": "text/plain",
                ".csv": "text/csv",
            }.get(p.suffix.lower(), "application/octet-stream")
        self.add_attachment(
            name or p.name, p.read_bytes(), log_time_ns=log_time_ns, media_type=media_type
        )

    # ------------------------------------------------------------------ disk

    def _unwritten_bytes(self) -> int:
        return self._sink.pending_bytes + sum(s.pending_bytes for s in self._retiring)

    def _drain(self, *, force: bool = False) -> bool:
        """Hand pending bytes to the OS (finished parts first); False if some are left."""
        if self._retiring:
            for sink in list(self._retiring):
                if sink.drain(force=force):
                    sink.fsync()
                    self._retire(sink)
        return self._sink.drain(force=force) and not self._retiring

    def _retire(self, sink: _Sink) -> None:
        sink.close()
        self._retiring.remove(sink)
        self._errors_done += sink.errors
        self._last_error = sink.last_error or self._last_error

    def _rotate_if_due(self) -> None:
        if self._max_file_bytes is None or self._sink.tell() < self._max_file_bytes:
            return
        try:
            fd, path = _create(part_path(self._first_path, self._part + 1), IfExists.NEW_NAME)
        except OSError as exc:
            # No next file (yet): count it, keep writing this part, try again later.
            self._sink.record_failure(exc)
            return
        self._writer.finish()  # type: ignore[no-untyped-call]  # mcap: untyped
        old = self._sink
        if old.drain(force=True):
            old.fsync()
            old.close()
            self._errors_done += old.errors
            self._last_error = old.last_error or self._last_error
        else:
            self._retiring.append(old)
        self._part += 1
        self._paths.append(path)
        self._path = path
        self._start_part(fd, path)
        _log.info("recording: part %d in %s", self._part, path)

    # ------------------------------------------------------------------ flushing

    def flush(self) -> None:
        """Close the open chunk (if any) and hand everything to the OS now."""
        with self._lock:
            self._check_open()
            self._flush_locked(force=True)

    def poll(self) -> bool:
        """Flush if the flush interval has passed; return whether it flushed.

        For callers that prefer their own timer (e.g. an asyncio task) to the
        background thread. Also retries bytes the file refused earlier.
        """
        with self._lock:
            if self._closed or self._flush_interval_s is None:
                return False
            if self._unwritten_bytes():
                self._drain()
            if not self._pending_messages:
                return False
            if self._clock() - self._last_flush < self._flush_interval_s:
                return False
            self._flush_locked()
            return True

    def _flush_due(self) -> bool:
        if self._flush_every_messages is not None and (
            self._pending_messages >= self._flush_every_messages
        ):
            return True
        if self._flush_every_bytes is not None and self._pending_bytes >= self._flush_every_bytes:
            return True
        return (
            self._flush_interval_s is not None
            and self._clock() - self._last_flush >= self._flush_interval_s
        )

    def _flush_locked(self, *, force: bool = False) -> None:
        self._writer.flush()  # type: ignore[no-untyped-call]  # mcap: untyped; the open chunk into the sink (the sink's flush drains)
        if force:
            self._drain(force=True)
        if self._fsync and not self._sink.pending_bytes:
            self._sink.fsync()
        self._pending_messages = 0
        self._pending_bytes = 0
        self._last_flush = self._clock()
        self._flushes += 1

    def _flush_loop(self) -> None:
        interval = self._flush_interval_s
        if interval is None:  # excluded by __init__
            return
        while not self._stop.wait(interval / 2):
            try:
                self.poll()
            except Exception:  # the thread must outlive anything; the writes report it
                _log.exception("recording %s: background flush failed", self._path)

    # ------------------------------------------------------------------ closing

    def close(self) -> None:
        """Finish the file (summary, indexes, footer), fsync it and close it. Idempotent,
        and never raises: what the disk still refuses is logged and left out."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()  # type: ignore[no-untyped-call]  # mcap: untyped
            except Exception:
                _log.exception("recording %s: cannot finish the file", self._path)
            for sink in [*self._retiring, self._sink]:
                if sink.drain(force=True):
                    sink.fsync()
                else:
                    _log.error("recording %s: %d bytes could not be written (%s)",
                               sink.path, sink.pending_bytes, sink.last_error)
                sink.close()
            self._retiring = [s for s in self._retiring if s.pending_bytes]

    def _check_open(self) -> None:
        if self._closed:
            raise RecorderClosedError(f"recorder for {self._path} is closed")

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
