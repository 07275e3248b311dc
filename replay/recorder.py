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

import json
import math
import operator
import os
import re
import struct
import sys
import threading
import time
from collections.abc import Callable, Mapping
from importlib import metadata as importlib_metadata
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from mcap.writer import CompressionType, IndexType, Writer

__all__ = [
    "FORMAT",
    "MESSAGE_ENCODING",
    "RECORDING_METADATA_NAME",
    "SCHEMA_ENCODING",
    "PayloadError",
    "Recorder",
    "RecorderClosedError",
    "RecorderError",
    "SchemaConflictError",
    "UnknownTopicError",
    "decode_payload",
    "encode_payload",
    "from_json_value",
    "to_json_value",
]

FORMAT = "skein-mcap-json/1"
"""Format tag written in the recording metadata; bump on incompatible change."""

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
RECORDING_METADATA_NAME = "skein.recording"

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


class Recorder:
    """Writes JSON messages to an MCAP file, one JSON schema per message type.

    Times are given by the caller (nanoseconds, any epoch the caller documents).
    The recorder's own `clock` (seconds, monotonic) only paces its flushes; inject
    a fake one in tests. Thread-safe: writes may come from several threads.

    Args:
        path: file to create. An existing file is an error (`FileExistsError`) unless
            `overwrite`: a restarted agent must not wipe the recording of its crash.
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
        overwrite: replace an existing file at `path`.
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
        overwrite: bool = False,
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
        codec = _compression(compression)

        self._path = Path(path)
        self._flush_interval_s = flush_interval_s
        self._flush_every_messages = flush_every_messages
        self._flush_every_bytes = flush_every_bytes
        self._fsync = fsync
        self._clock = clock
        self._lock = threading.RLock()
        self._schemas: dict[str, tuple[int, bytes]] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._sequence: dict[int, int] = {}
        self._closed = False
        self._messages = 0
        self._payload_bytes = 0
        self._pending_messages = 0
        self._pending_bytes = 0
        self._flushes = 0

        self._file = open(self._path, "wb" if overwrite else "xb")  # noqa: SIM115 - see close()
        try:
            self._writer = Writer(
                self._file,
                chunk_size=chunk_size,
                compression=codec,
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
                    "compression": codec.name.lower(),
                    "message_encoding": MESSAGE_ENCODING,
                    "schema_encoding": SCHEMA_ENCODING,
                    "float_encoding": (
                        "finite: JSON number (repr round trip); +inf 'Infinity', -inf "
                        "'-Infinity', NaN 0x7ff8000000000000 'NaN', other NaN "
                        "'NaN:0x<16 hex bits>'; strings of those forms get one leading '~'"
                    ),
                },
            )
            for name, record in (metadata or {}).items():
                self.add_metadata(name, record)
            self._file.flush()
        except BaseException:
            self._file.close()
            raise
        self._last_flush = self._clock()

        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if background_flush:
            self._thread = threading.Thread(
                target=self._flush_loop, name=f"recorder-flush:{self._path.name}", daemon=True
            )
            self._thread.start()

    # ------------------------------------------------------------------ properties

    @property
    def path(self) -> Path:
        return self._path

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
            channel_id = self._writer.register_channel(
                topic, MESSAGE_ENCODING, schema_id, dict(metadata or {})
            )
            self._channels[topic] = (channel_id, schema_name)
            self._sequence[channel_id] = 0
            return channel_id

    # ------------------------------------------------------------------ writing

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
        received). `publish_time_ns` defaults to `log_time_ns`.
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
            # A chunk the writer closed by size is now in the file's buffer: pass it on.
            self._file.flush()
            self._messages += 1
            self._payload_bytes += len(data)
            self._pending_messages += 1
            self._pending_bytes += len(data)
            if self._flush_due():
                self._flush_locked()

    def add_metadata(self, name: str, record: Mapping[str, str]) -> None:
        """Write an MCAP metadata record (string keys and values)."""
        data = dict(record)
        for k, v in data.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise PayloadError(f"metadata {name!r}: keys and values must be str ({k!r})")
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, data)
            self._file.flush()

    def add_attachment(
        self,
        name: str,
        data: bytes,
        *,
        log_time_ns: int,
        media_type: str = "application/octet-stream",
        create_time_ns: int = 0,
    ) -> None:
        """Write an MCAP attachment (e.g. the scenario file the flight used)."""
        log_time = _time_ns(log_time_ns, "log_time_ns")
        create_time = _time_ns(create_time_ns, "create_time_ns")
        with self._lock:
            self._check_open()
            self._writer.add_attachment(create_time, log_time, name, media_type, bytes(data))
            self._file.flush()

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

    # ------------------------------------------------------------------ flushing

    def flush(self) -> None:
        """Close the open chunk (if any) and hand everything to the OS now."""
        with self._lock:
            self._check_open()
            self._flush_locked()

    def poll(self) -> bool:
        """Flush if the flush interval has passed; return whether it flushed.

        For callers that prefer their own timer (e.g. an asyncio task) to the
        background thread.
        """
        with self._lock:
            if self._closed or self._flush_interval_s is None:
                return False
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

    def _flush_locked(self) -> None:
        self._writer.flush()  # type: ignore[no-untyped-call]  # mcap: untyped
        if self._fsync:
            os.fsync(self._file.fileno())
        self._pending_messages = 0
        self._pending_bytes = 0
        self._last_flush = self._clock()
        self._flushes += 1

    def _flush_loop(self) -> None:
        interval = self._flush_interval_s
        if interval is None:  # excluded by __init__
            return
        while not self._stop.wait(interval / 2):
            self.poll()

    # ------------------------------------------------------------------ closing

    def close(self) -> None:
        """Finish the file (summary, indexes, footer), fsync it and close it. Idempotent."""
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
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                self._file.close()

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
