"""Read recordings written by `replay.recorder`, finished or cut short.

A finished file ends with a summary (schemas, channels, statistics, chunk index)
and a footer: it is read through that index. A file whose writer was killed has
neither; it is read linearly, chunk after chunk, up to the last complete record,
and the unreadable tail (the chunk that was open at the kill, possibly cut in the
middle) is reported, not raised. `Recording.complete` tells which case it is.

Messages come back in file order (the order they were written), payloads decoded
with `replay.recorder.decode_payload`, so floats are bit-for-bit what was recorded.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    Footer,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk

from replay.recorder import MESSAGE_ENCODING, PayloadError, decode_payload

__all__ = [
    "IncompleteRecordingError",
    "RecordedAttachment",
    "RecordedMessage",
    "Recording",
    "RecordingError",
    "RecordingSummary",
    "TopicSummary",
    "is_complete",
    "read_messages",
    "summary",
]

_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_BODY = 8 + 8 + 4
_FOOTER_RECORD = 1 + 8 + _FOOTER_BODY


class RecordingError(ValueError):
    """The file is not a readable MCAP recording (wrong format or corrupt index)."""


class IncompleteRecordingError(RecordingError):
    """The index was asked for, but the file has no valid summary and footer."""


class _TruncatedError(EOFError):
    """A record runs past the end of the file."""


@dataclass(frozen=True)
class RecordedMessage:
    """One recorded message, payload decoded."""

    topic: str
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    payload: dict[str, Any]


@dataclass(frozen=True)
class RecordedAttachment:
    name: str
    media_type: str
    log_time_ns: int
    create_time_ns: int
    data: bytes = field(repr=False)


@dataclass(frozen=True)
class TopicSummary:
    topic: str
    schema_name: str
    message_count: int


@dataclass(frozen=True)
class RecordingSummary:
    """What a recording holds.

    `readable_bytes` is where reading stopped: the file size for a complete file,
    the end of the last complete record otherwise. `stop_reason` says why a linear
    read stopped early (``None`` when it reached the footer or for an indexed read).
    """

    path: Path
    complete: bool
    message_count: int
    start_ns: int | None
    end_ns: int | None
    topics: dict[str, TopicSummary]
    metadata: dict[str, dict[str, str]]
    attachment_names: tuple[str, ...]
    chunk_count: int
    file_bytes: int
    readable_bytes: int
    stop_reason: str | None


class _StrictReader:
    """File wrapper whose `read(n)` raises `_TruncatedError` instead of returning short.

    mcap's own stream returns a short read at the end of a cut file and then parses
    whatever it got; this turns a cut record into a clean stop.
    """

    def __init__(self, f: BinaryIO) -> None:
        self._f = f
        self.pos = f.tell()

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.pos += len(data)
        if n >= 0 and len(data) < n:
            raise _TruncatedError(f"record cut at byte {self.pos}")
        return data


@dataclass
class _ScanState:
    readable_bytes: int = 0
    stop_reason: str | None = None
    footer_seen: bool = False
    chunk_count: int = 0


@dataclass
class _Index:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    statistics: Statistics | None
    chunk_indexes: list[ChunkIndex]
    metadata_indexes: list[MetadataIndex]
    attachment_indexes: list[AttachmentIndex]
    file_bytes: int


# ----------------------------------------------------------------------------- index


def _read_index(f: BinaryIO) -> _Index | None:
    """The summary of a finished file, or None if magic, footer or summary CRC is wrong."""
    size = f.seek(0, io.SEEK_END)
    if size < 2 * MAGIC_SIZE + _FOOTER_RECORD:
        return None
    f.seek(0)
    if f.read(MAGIC_SIZE) != _MAGIC:
        return None
    f.seek(size - MAGIC_SIZE)
    if f.read(MAGIC_SIZE) != _MAGIC:
        return None
    footer_at = size - MAGIC_SIZE - _FOOTER_RECORD
    f.seek(footer_at)
    opcode, length = struct.unpack("<BQ", f.read(9))
    if opcode != Opcode.FOOTER or length != _FOOTER_BODY:
        return None
    footer = Footer.read(ReadDataStream(f))
    if not 0 < footer.summary_start < footer_at:
        return None
    f.seek(footer.summary_start)
    covered = f.read(size - MAGIC_SIZE - 4 - footer.summary_start)
    if footer.summary_crc != 0 and zlib.crc32(covered) != footer.summary_crc:
        return None
    index = _Index({}, {}, None, [], [], [], size)
    stream = io.BytesIO(covered[: footer_at - footer.summary_start])
    try:
        for record in StreamReader(_StrictReader(stream), skip_magic=True).records:  # type: ignore[arg-type]
            if isinstance(record, Schema):
                index.schemas[record.id] = record
            elif isinstance(record, Channel):
                index.channels[record.id] = record
            elif isinstance(record, Statistics):
                index.statistics = record
            elif isinstance(record, ChunkIndex):
                index.chunk_indexes.append(record)
            elif isinstance(record, MetadataIndex):
                index.metadata_indexes.append(record)
            elif isinstance(record, AttachmentIndex):
                index.attachment_indexes.append(record)
    except _TruncatedError:
        pass  # the summary section ends where the footer starts
    except (McapError, ValueError, struct.error):
        return None
    index.chunk_indexes.sort(key=lambda ci: ci.chunk_start_offset)
    return index


def _read_record_at(f: BinaryIO, offset: int, expected: Opcode) -> ReadDataStream:
    f.seek(offset)
    strict = _StrictReader(f)
    opcode = strict.read(1)[0]
    if opcode != expected:
        raise RecordingError(f"expected {expected.name} at byte {offset}, found opcode {opcode}")
    strict.read(8)
    return ReadDataStream(strict)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- linear scan

_CHUNK_ERRORS: tuple[type[BaseException], ...] = (McapError, ValueError, RuntimeError)
try:  # zstandard is an mcap dependency; its error is not a subclass of the above
    import zstandard

    _CHUNK_ERRORS = (*_CHUNK_ERRORS, zstandard.ZstdError)
except ImportError:  # pragma: no cover - mcap then cannot read zstd chunks anyway
    pass
_INDEXED_CHUNK_ERRORS: tuple[type[BaseException], ...] = (*_CHUNK_ERRORS, _TruncatedError)


def _scan(f: BinaryIO, state: _ScanState, *, open_chunks: bool) -> Iterator[Any]:
    """Yield the file's records in order, stopping quietly at the first unreadable one.

    With `open_chunks`, the schemas, channels and messages inside chunks are yielded
    instead of the chunks.
    """
    f.seek(0)
    if f.read(MAGIC_SIZE) != _MAGIC:
        f.seek(0)
        head = f.read(MAGIC_SIZE)
        if len(head) == MAGIC_SIZE or not _MAGIC.startswith(head):
            raise RecordingError("not an MCAP file (wrong magic bytes)")
        state.stop_reason = "file shorter than the MCAP magic"
        return
    state.readable_bytes = MAGIC_SIZE
    strict = _StrictReader(f)
    records = StreamReader(strict, skip_magic=True, emit_chunks=True).records  # type: ignore[arg-type]
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except _TruncatedError:
            if strict.pos == state.readable_bytes:
                state.stop_reason = "file ends without a footer (the writer did not close it)"
            else:
                state.stop_reason = (
                    f"record cut at byte {state.readable_bytes} (the writer stopped mid-write)"
                )
            return
        except (McapError, ValueError, struct.error, UnicodeDecodeError) as e:
            state.stop_reason = f"unreadable record at byte {state.readable_bytes}: {e}"
            return
        if isinstance(record, Chunk):
            if open_chunks:
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except _CHUNK_ERRORS as e:
                    state.stop_reason = f"corrupt chunk at byte {state.readable_bytes}: {e}"
                    return
            state.chunk_count += 1
            state.readable_bytes = strict.pos
            if open_chunks:
                yield from inner
            else:
                yield record
            continue
        state.readable_bytes = strict.pos
        if isinstance(record, Footer):
            state.footer_seen = True
            try:
                magic = strict.read(MAGIC_SIZE)
            except _TruncatedError:
                magic = b""
            if magic == _MAGIC:
                state.readable_bytes = strict.pos
            else:
                state.stop_reason = "footer without the closing magic bytes"
            return
        yield record


# ----------------------------------------------------------------------------- decoding


def _message(
    record: Message, channels: dict[int, Channel], schemas: dict[int, Schema]
) -> RecordedMessage:
    channel = channels.get(record.channel_id)
    if channel is None:
        raise RecordingError(f"message on unknown channel {record.channel_id}")
    schema = schemas.get(channel.schema_id)
    if channel.message_encoding != MESSAGE_ENCODING:
        raise RecordingError(
            f"topic {channel.topic!r}: message encoding {channel.message_encoding!r}, "
            f"not {MESSAGE_ENCODING!r}"
        )
    try:
        payload = decode_payload(record.data)
    except (ValueError, PayloadError) as e:
        raise RecordingError(
            f"topic {channel.topic!r} at log time {record.log_time} ns: undecodable payload: {e}"
        ) from None
    return RecordedMessage(
        topic=channel.topic,
        schema_name=schema.name if schema is not None else "",
        log_time_ns=record.log_time,
        publish_time_ns=record.publish_time,
        sequence=record.sequence,
        payload=payload,
    )


def _topic_set(topics: str | Iterable[str] | None) -> set[str] | None:
    if topics is None:
        return None
    if isinstance(topics, str):
        return {topics}
    return set(topics)


# ----------------------------------------------------------------------------- public API


class Recording:
    """A recording on disk.

    Args:
        path: the MCAP file.
        use_index: ``None`` reads through the index when the file is complete and
            linearly otherwise; ``True`` insists on the index (raises
            `IncompleteRecordingError` for a cut file); ``False`` always reads linearly.

    Every method reopens the file, so a `Recording` can also follow a file that is
    still being written (linearly: only closed chunks are visible).
    """

    def __init__(self, path: str | os.PathLike[str], *, use_index: bool | None = None) -> None:
        self.path = Path(path)
        with open(self.path, "rb") as f:
            self._index_at_open = _read_index(f)
        self.complete = self._index_at_open is not None
        if use_index and not self.complete:
            raise IncompleteRecordingError(
                f"{self.path}: no valid summary and footer (writer stopped before closing)"
            )
        self.use_index = self.complete if use_index is None else use_index
        self._last_scan: _ScanState | None = None

    @property
    def stop_reason(self) -> str | None:
        """Why the last linear read stopped before a footer (None if it did not)."""
        return self._last_scan.stop_reason if self._last_scan is not None else None

    def _indexed(self, f: BinaryIO) -> _Index:
        index = _read_index(f)
        if index is None:
            raise IncompleteRecordingError(f"{self.path}: its index is no longer valid")
        return index

    def messages(self, topics: str | Iterable[str] | None = None) -> Iterator[RecordedMessage]:
        """Yield the recorded messages (of `topics` only, if given) in file order."""
        wanted = _topic_set(topics)
        with open(self.path, "rb") as f:
            if self.use_index:
                yield from self._indexed_messages(f, wanted)
            else:
                yield from self._linear_messages(f, wanted)

    def _indexed_messages(self, f: BinaryIO, wanted: set[str] | None) -> Iterator[RecordedMessage]:
        index = self._indexed(f)
        channel_ids = (
            None
            if wanted is None
            else {cid for cid, ch in index.channels.items() if ch.topic in wanted}
        )
        for chunk_index in index.chunk_indexes:
            present = chunk_index.message_index_offsets.keys()
            if channel_ids is not None and present and not channel_ids & present:
                continue
            stream = _read_record_at(f, chunk_index.chunk_start_offset, Opcode.CHUNK)
            try:
                chunk = Chunk.read(stream)
                inner = breakup_chunk(chunk, validate_crc=True)
            except _INDEXED_CHUNK_ERRORS as e:
                raise RecordingError(
                    f"{self.path}: chunk at byte {chunk_index.chunk_start_offset}: {e}"
                ) from None
            for record in inner:
                if isinstance(record, Message) and (
                    channel_ids is None or record.channel_id in channel_ids
                ):
                    yield _message(record, index.channels, index.schemas)

    def _linear_messages(self, f: BinaryIO, wanted: set[str] | None) -> Iterator[RecordedMessage]:
        state = _ScanState()
        self._last_scan = state
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for record in _scan(f, state, open_chunks=True):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if wanted is None or (channel is not None and channel.topic in wanted):
                    yield _message(record, channels, schemas)

    def topics(self) -> dict[str, str]:
        """Topic -> schema name, for every registered topic that was written."""
        schemas, channels = self._schemas_and_channels()
        return {
            ch.topic: (schemas[ch.schema_id].name if ch.schema_id in schemas else "")
            for ch in channels.values()
        }

    def schemas(self) -> dict[str, dict[str, Any]]:
        """Schema name -> the JSON schema as recorded."""
        schemas, _ = self._schemas_and_channels()
        return {s.name: json.loads(s.data) for s in schemas.values()}

    def _schemas_and_channels(self) -> tuple[dict[int, Schema], dict[int, Channel]]:
        with open(self.path, "rb") as f:
            if self.use_index:
                index = self._indexed(f)
                return index.schemas, index.channels
            state = _ScanState()
            self._last_scan = state
            schemas: dict[int, Schema] = {}
            channels: dict[int, Channel] = {}
            for record in _scan(f, state, open_chunks=True):
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
            return schemas, channels

    def metadata(self) -> dict[str, dict[str, str]]:
        """MCAP metadata records, by name (a later record of the same name wins)."""
        out: dict[str, dict[str, str]] = {}
        with open(self.path, "rb") as f:
            if self.use_index:
                for mi in self._indexed(f).metadata_indexes:
                    record = Metadata.read(_read_record_at(f, mi.offset, Opcode.METADATA))
                    out[record.name] = dict(record.metadata)
                return out
            state = _ScanState()
            self._last_scan = state
            for record in _scan(f, state, open_chunks=False):
                if isinstance(record, Metadata):
                    out[record.name] = dict(record.metadata)
        return out

    def attachments(self) -> list[RecordedAttachment]:
        """MCAP attachments, in file order."""
        found: list[Attachment] = []
        with open(self.path, "rb") as f:
            if self.use_index:
                for ai in self._indexed(f).attachment_indexes:
                    found.append(Attachment.read(_read_record_at(f, ai.offset, Opcode.ATTACHMENT)))
            else:
                state = _ScanState()
                self._last_scan = state
                found = [r for r in _scan(f, state, open_chunks=False) if isinstance(r, Attachment)]
        return [
            RecordedAttachment(a.name, a.media_type, a.log_time, a.create_time, a.data)
            for a in found
        ]

    def summary(self) -> RecordingSummary:
        """Counts per topic, time range, completeness and what else the file holds."""
        if self.use_index:
            return self._indexed_summary()
        return self._linear_summary()

    def _indexed_summary(self) -> RecordingSummary:
        with open(self.path, "rb") as f:
            index = self._indexed(f)
        stats = index.statistics
        counts = dict(stats.channel_message_counts) if stats is not None else {}
        topics = {}
        for cid, ch in index.channels.items():
            schema = index.schemas.get(ch.schema_id)
            topics[ch.topic] = TopicSummary(
                ch.topic, schema.name if schema else "", counts.get(cid, 0)
            )
        total = stats.message_count if stats is not None else 0
        return RecordingSummary(
            path=self.path,
            complete=True,
            message_count=total,
            start_ns=stats.message_start_time if stats is not None and total else None,
            end_ns=stats.message_end_time if stats is not None and total else None,
            topics=topics,
            metadata=self.metadata(),
            attachment_names=tuple(a.name for a in index.attachment_indexes),
            chunk_count=len(index.chunk_indexes),
            file_bytes=index.file_bytes,
            readable_bytes=index.file_bytes,
            stop_reason=None,
        )

    def _linear_summary(self) -> RecordingSummary:
        state = _ScanState()
        self._last_scan = state
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        counts: dict[int, int] = {}
        metadata: dict[str, dict[str, str]] = {}
        attachments: list[str] = []
        start: int | None = None
        end: int | None = None
        with open(self.path, "rb") as f:
            file_bytes = f.seek(0, io.SEEK_END)
            for record in _scan(f, state, open_chunks=True):
                if isinstance(record, Message):
                    counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
                    t = record.log_time
                    start = t if start is None else min(start, t)
                    end = t if end is None else max(end, t)
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    attachments.append(record.name)
        topics = {}
        for cid, ch in channels.items():
            schema = schemas.get(ch.schema_id)
            name = schema.name if schema else ""
            topics[ch.topic] = TopicSummary(ch.topic, name, counts.get(cid, 0))
        return RecordingSummary(
            path=self.path,
            complete=self.complete,
            message_count=sum(counts.values()),
            start_ns=start,
            end_ns=end,
            topics=topics,
            metadata=metadata,
            attachment_names=tuple(attachments),
            chunk_count=state.chunk_count,
            file_bytes=file_bytes,
            readable_bytes=state.readable_bytes,
            stop_reason=state.stop_reason,
        )


def read_messages(
    path: str | os.PathLike[str],
    topics: str | Iterable[str] | None = None,
    *,
    use_index: bool | None = None,
) -> Iterator[RecordedMessage]:
    """Yield the messages of a recording in file order; see `Recording`."""
    yield from Recording(path, use_index=use_index).messages(topics)


def summary(path: str | os.PathLike[str], *, use_index: bool | None = None) -> RecordingSummary:
    """Counts per topic, time range and the complete flag of a recording."""
    return Recording(path, use_index=use_index).summary()


def is_complete(path: str | os.PathLike[str]) -> bool:
    """Whether the file has a valid summary and footer (its writer closed it)."""
    return Recording(path).complete
