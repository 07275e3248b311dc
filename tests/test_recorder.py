"""MCAP recorder and reader: round trips, lossless floats, truncated files, a real SIGKILL."""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from mcap.reader import make_reader

from replay.reader import (
    IncompleteRecordingError,
    Recording,
    RecordingError,
    is_complete,
    read_messages,
    summary,
)
from replay.recorder import (
    FORMAT,
    RECORDING_METADATA_NAME,
    IfExists,
    PayloadError,
    Recorder,
    RecorderClosedError,
    SchemaConflictError,
    UnknownTopicError,
    decode_payload,
    encode_payload,
)

REPO = Path(__file__).resolve().parents[1]

STATE_SCHEMA: dict[str, Any] = {
    "title": "skein.test.State",
    "type": "object",
    "properties": {
        "uav": {"type": "string"},
        "i": {"type": "integer"},
        "position_enu_m": {"type": "array", "items": {"type": "number"}},
        "ok": {"type": "boolean"},
        "note": {"type": ["string", "null"]},
    },
    "required": ["uav", "i", "position_enu_m"],
}
SOLVE_SCHEMA: dict[str, Any] = {
    "title": "skein.test.Solve",
    "type": "object",
    "properties": {
        "step": {"type": "integer"},
        "objective": {"type": "number"},
        "plan": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        "status": {"type": "string"},
    },
    "required": ["step", "objective", "plan", "status"],
}


def bits(x: float) -> int:
    return int(struct.unpack("<Q", struct.pack("<d", x))[0])


def from_bits(b: int) -> float:
    return float(struct.unpack("<d", struct.pack("<Q", b))[0])


def same_bits(a: Any, b: Any) -> bool:
    """Structural equality where floats compare by their IEEE-754 bits."""
    if isinstance(a, float) or isinstance(b, float):
        return type(a) is float and type(b) is float and bits(a) == bits(b)
    if isinstance(a, dict):
        return (
            isinstance(b, dict) and a.keys() == b.keys() and all(same_bits(a[k], b[k]) for k in a)
        )
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(same_bits, a, b))
    return type(a) is type(b) and a == b


def _messages(n: int) -> list[tuple[str, int, dict[str, Any]]]:
    rng = np.random.default_rng(7)
    out = []
    for i in range(n):
        if i % 3 == 0:
            payload: dict[str, Any] = {
                "step": i,
                "objective": float(rng.normal()),
                "plan": rng.normal(size=(11, 3)).tolist(),
                "status": "optimal" if i % 2 else "incumbent",
            }
            out.append(("/uav1/solve", 1_000_000 * i, payload))
        else:
            uav = "uav1" if i % 3 == 1 else "uav2"
            payload = {
                "uav": uav,
                "i": i,
                "position_enu_m": rng.normal(size=3).tolist(),
                "ok": bool(i % 2),
                "note": None if i % 5 else "ünïcode ✓",
            }
            out.append((f"/{uav}/state", 1_000_000 * i + 17, payload))
    return out


def _record(path: Path, messages: list[tuple[str, int, dict[str, Any]]], **kwargs: Any) -> None:
    with Recorder(path, **kwargs) as rec:
        rec.register("/uav1/solve", "skein.test.Solve", SOLVE_SCHEMA)
        rec.register("/uav1/state", "skein.test.State", STATE_SCHEMA)
        rec.register("/uav2/state", "skein.test.State", STATE_SCHEMA)
        for topic, t, payload in messages:
            rec.write(topic, t, payload)


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("compression", ["auto", "zstd", "lz4", "none"])
def test_round_trip_many_messages_both_reader_paths(tmp_path: Path, compression: str) -> None:
    path = tmp_path / "flight.mcap"
    expected = _messages(3000)
    _record(path, expected, chunk_size=16 * 1024, compression=compression)

    assert is_complete(path)
    indexed = list(read_messages(path, use_index=True))
    linear = list(read_messages(path, use_index=False))
    assert indexed == linear
    assert [(m.topic, m.log_time_ns, m.payload) for m in indexed] == expected
    assert all(m.publish_time_ns == m.log_time_ns for m in indexed)
    # per-channel sequence numbers count up from zero
    for topic in ("/uav1/solve", "/uav1/state", "/uav2/state"):
        seqs = [m.sequence for m in indexed if m.topic == topic]
        assert seqs == list(range(len(seqs)))
    # every payload is valid under the schema its channel was registered with
    validators = {
        name: jsonschema.Draft202012Validator(schema)
        for name, schema in Recording(path).schemas().items()
    }
    for m in indexed[::10]:
        validators[m.schema_name].validate(m.payload)


def test_topic_filter_on_both_paths(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    expected = _messages(900)
    _record(path, expected, chunk_size=4 * 1024)
    want = [(t, ts, p) for t, ts, p in expected if t == "/uav2/state"]
    for use_index in (True, False):
        got = [
            (m.topic, m.log_time_ns, m.payload)
            for m in read_messages(path, "/uav2/state", use_index=use_index)
        ]
        assert got == want
        both = list(read_messages(path, ["/uav1/solve", "/uav2/state"], use_index=use_index))
        assert {m.topic for m in both} == {"/uav1/solve", "/uav2/state"}
        assert len(both) == len(want) + sum(t == "/uav1/solve" for t, _, _ in expected)


def test_one_schema_per_type_seen_by_mcap_itself(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    _record(path, _messages(30))
    with open(path, "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        assert s is not None
        assert sorted(sch.name for sch in s.schemas.values()) == [
            "skein.test.Solve",
            "skein.test.State",
        ]
        assert all(sch.encoding == "jsonschema" for sch in s.schemas.values())
        by_topic = {ch.topic: s.schemas[ch.schema_id].name for ch in s.channels.values()}
        assert by_topic == {
            "/uav1/solve": "skein.test.Solve",
            "/uav1/state": "skein.test.State",
            "/uav2/state": "skein.test.State",
        }
        assert all(ch.message_encoding == "json" for ch in s.channels.values())
        assert (
            json.loads(
                next(sch.data for sch in s.schemas.values() if sch.name == "skein.test.State")
            )
            == STATE_SCHEMA
        )
        count = sum(1 for _ in reader.iter_messages())
    assert count == 30
    assert Recording(path).topics() == by_topic
    assert Recording(path, use_index=False).topics() == by_topic


def test_register_rules(tmp_path: Path) -> None:
    with Recorder(tmp_path / "r.mcap") as rec:
        a = rec.register("/a", "T", {"type": "object"})
        assert rec.register("/a", "T", b'{"type": "object"}') == a  # same schema, any spelling
        b = rec.register("/b", "T", {"type": "object"})
        assert b != a
        with pytest.raises(SchemaConflictError):
            rec.register("/c", "T", {"type": "object", "required": ["x"]})
        with pytest.raises(SchemaConflictError):
            rec.register("/a", "U", {"type": "object"})
        with pytest.raises(SchemaConflictError):
            rec.register("/d", "V", b"not json")
        with pytest.raises(UnknownTopicError):
            rec.write("/nope", 0, {})
        assert rec.topics == {"/a": "T", "/b": "T"}


def test_write_checks_times_and_payloads(tmp_path: Path) -> None:
    with Recorder(tmp_path / "r.mcap") as rec:
        rec.register("/a", "T", {"type": "object"})
        for bad_time in (-1, 1.5, True, 2**64, "3"):
            with pytest.raises(PayloadError):
                rec.write("/a", bad_time, {})  # type: ignore[arg-type]
        with pytest.raises(PayloadError, match=r"a\.b"):
            rec.write("/a", 0, {"a": {"b": {1: 2}}})
        for bad in ({"x": object()}, {"x": 1j}, {"x": {1, 2}}, {"x": np.array([1j])}):
            with pytest.raises(PayloadError):
                rec.write("/a", 0, bad)
        with pytest.raises(PayloadError):
            rec.write("/a", 0, [1, 2])  # type: ignore[arg-type]
        with pytest.raises(PayloadError):
            rec.write("/a", 0, b"{not json")
        with pytest.raises(PayloadError):
            rec.write("/a", 0, b"[1, 2]")
        rec.write("/a", 5, b'{"raw": [1, 2.5]}', publish_time_ns=3)
        assert rec.message_count == 1
    (msg,) = read_messages(tmp_path / "r.mcap")
    assert (msg.payload, msg.log_time_ns, msg.publish_time_ns) == ({"raw": [1, 2.5]}, 5, 3)


def test_closed_recorder_refuses_and_close_is_idempotent(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "r.mcap")
    rec.register("/a", "T", {"type": "object"})
    rec.close()
    rec.close()
    assert rec.closed
    with pytest.raises(RecorderClosedError):
        rec.write("/a", 0, {})
    with pytest.raises(RecorderClosedError):
        rec.register("/b", "T", {"type": "object"})
    with pytest.raises(ValueError):
        Recorder(tmp_path / "x.mcap", compression="brotli")
    with pytest.raises(FileExistsError):
        Recorder(tmp_path / "r.mcap")  # a recording is never overwritten by accident
    assert len(list(read_messages(tmp_path / "r.mcap"))) == 0
    Recorder(tmp_path / "r.mcap", if_exists=IfExists.OVERWRITE).close()


def test_numpy_values_become_plain_json(tmp_path: Path) -> None:
    payload = {
        "f64": np.array([[1.5, -2.25], [1e-300, 3.0]]),
        "f32": np.array([0.1, 3.4e38], dtype=np.float32),
        "i64": np.arange(3, dtype=np.int64),
        "u8": np.array([255], dtype=np.uint8),
        "b": np.array([True, False]),
        "scalars": [np.float64(0.5), np.float32(0.25), np.int32(-4), np.bool_(True)],
        "zero_d": np.array(7.0),
        "tuple": (1, "a"),
        "nan_in_array": np.array([np.nan, np.inf, -np.inf, 1.0]),
    }
    back = decode_payload(encode_payload(payload))
    assert back["f64"] == [[1.5, -2.25], [1e-300, 3.0]]
    assert back["f32"] == [float(np.float32(0.1)), float(np.float32(3.4e38))]  # exact widening
    assert back["i64"] == [0, 1, 2] and back["u8"] == [255] and back["b"] == [True, False]
    assert same_bits(back["scalars"], [0.5, 0.25, -4, True])
    assert back["zero_d"] == 7.0 and back["tuple"] == [1, "a"]
    assert same_bits(back["nan_in_array"], [math.nan, math.inf, -math.inf, 1.0])


# ----------------------------------------------------------------------------- lossless floats


@given(st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True))
@example(-0.0)
@example(5e-324)
@example(from_bits(0x7FF0000000000001))  # signalling NaN
@example(from_bits(0xFFF8000000000000))  # negative quiet NaN
@example(from_bits(0x7FF8DEADBEEF0001))  # NaN with a payload
def test_any_float_round_trips_bit_for_bit(x: float) -> None:
    payload = {"x": x, "nested": [x, {"y": [x]}], "array": np.array([x, x])}
    back = decode_payload(encode_payload(payload))
    assert same_bits(back, {"x": x, "nested": [x, {"y": [x]}], "array": [x, x]})


@given(st.integers(0, 2**64 - 1))
def test_every_float64_bit_pattern_round_trips(b: int) -> None:
    x = from_bits(b)
    data = encode_payload({"x": x})
    json.loads(data)  # always standard JSON: no bare NaN / Infinity tokens
    assert bits(decode_payload(data)["x"]) == b


reserved_looking = st.from_regex(r"\A~*(NaN|Infinity|-Infinity|NaN:0x[0-9a-f]{16})\Z")


@given(st.lists(st.one_of(st.text(), reserved_looking), max_size=6), st.text(), reserved_looking)
def test_every_string_round_trips(values: list[str], key: str, odd: str) -> None:
    payload = {"values": values, key: odd, "odd": odd}
    assert decode_payload(encode_payload(payload)) == payload


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8)
    | reserved_looking,
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4)
    ),
    max_leaves=20,
)


@given(st.dictionaries(st.text(max_size=6), json_values, max_size=5))
def test_nested_payloads_round_trip_bit_for_bit(payload: dict[str, Any]) -> None:
    assert same_bits(decode_payload(encode_payload(payload)), payload)


def test_special_floats_survive_the_file_on_both_paths(tmp_path: Path) -> None:
    specials = [
        math.nan,
        -math.nan,
        math.inf,
        -math.inf,
        -0.0,
        0.0,
        5e-324,
        1.7976931348623157e308,
        0.1 + 0.2,
        from_bits(0x7FF0000000000001),
        from_bits(0x7FF8DEADBEEF0001),
        from_bits(0xFFFFFFFFFFFFFFFF),
    ]
    payload = {"values": specials, "text": ["NaN", "~Infinity", "x"], "np": np.array(specials)}
    path = tmp_path / "special.mcap"
    with Recorder(path) as rec:
        rec.register("/s", "S", {"type": "object"})
        rec.write("/s", 1, payload)
    expected = {"values": specials, "text": ["NaN", "~Infinity", "x"], "np": specials}
    for use_index in (True, False):
        (msg,) = read_messages(path, use_index=use_index)
        assert same_bits(msg.payload, expected)


# ----------------------------------------------------------------------------- cut files


def test_truncated_file_reads_a_prefix_at_every_cut(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    expected = _messages(240)
    _record(path, expected, chunk_size=2 * 1024, metadata={"scenario": {"name": "cut-test"}})
    data = path.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    previous = 0
    seen_counts = set()
    for cut in [*range(0, len(data), max(1, len(data) // 100)), len(data) - 1, len(data)]:
        cut_path.write_bytes(data[:cut])
        rec = Recording(cut_path)
        assert rec.complete == (cut == len(data))
        got = list(rec.messages())
        assert [(m.topic, m.log_time_ns, m.payload) for m in got] == expected[: len(got)]
        assert len(got) >= previous  # more file, never fewer messages
        previous = len(got)
        seen_counts.add(len(got))
        s = rec.summary()
        assert s.message_count == len(got)
        assert s.readable_bytes <= cut
        if not rec.complete and cut > 0:
            assert s.stop_reason is not None
    assert previous == len(expected)
    assert len(seen_counts) > 10  # the cuts really landed between many chunks


def test_index_refused_for_a_cut_file_and_garbage_rejected(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    _record(path, _messages(50))
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:-5])
    with pytest.raises(IncompleteRecordingError):
        Recording(cut, use_index=True)
    assert len(list(read_messages(cut))) == 50  # only the footer was lost
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(RecordingError):
        list(read_messages(junk))


def test_summary_counts_times_and_complete_flag(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    expected = _messages(600)
    _record(path, expected, chunk_size=4 * 1024)
    indexed = summary(path)
    linear = summary(path, use_index=False)
    for s in (indexed, linear):
        assert s.complete
        assert s.message_count == 600
        assert s.start_ns == min(t for _, t, _ in expected)
        assert s.end_ns == max(t for _, t, _ in expected)
        assert {k: v.message_count for k, v in s.topics.items()} == {
            topic: sum(t == topic for t, _, _ in expected)
            for topic in ("/uav1/solve", "/uav1/state", "/uav2/state")
        }
        assert s.topics["/uav2/state"].schema_name == "skein.test.State"
        assert s.chunk_count > 5
        assert s.readable_bytes == s.file_bytes == path.stat().st_size
        assert s.stop_reason is None
    assert indexed.chunk_count == linear.chunk_count


def test_metadata_and_attachments_in_whole_and_cut_files(tmp_path: Path) -> None:
    scenario = tmp_path / "paper-2d.yaml"
    scenario.write_text("dimensions: 2\nwaypoints: []\n")
    path = tmp_path / "flight.mcap"
    with Recorder(path, metadata={"scenario": {"name": "paper-2d", "seed": "3"}}) as rec:
        rec.attach_file(scenario, log_time_ns=10)
        rec.register("/a", "T", {"type": "object"})
        for i in range(200):
            rec.write("/a", i, {"i": i, "pad": "x" * 200})
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    for p in (path, cut):
        rec_file = Recording(p)
        meta = rec_file.metadata()
        assert meta["scenario"] == {"name": "paper-2d", "seed": "3"}
        assert meta[RECORDING_METADATA_NAME]["format"] == FORMAT
        assert meta[RECORDING_METADATA_NAME]["software"] == "skein"
        (att,) = rec_file.attachments()
        assert (att.name, att.media_type, att.log_time_ns) == (
            "paper-2d.yaml",
            "application/yaml",
            10,
        )
        assert att.data == scenario.read_bytes()
        assert rec_file.summary().attachment_names == ("paper-2d.yaml",)
    assert not Recording(cut).complete


# ----------------------------------------------------------------------------- flushing


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_time_based_flush_makes_messages_readable_while_open(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    clock = FakeClock()
    with Recorder(path, flush_interval_s=1.0, clock=clock) as rec:
        rec.register("/a", "T", {"type": "object"})
        for i in range(3):
            rec.write("/a", i, {"i": i})
        assert len(list(read_messages(path))) == 0  # all in the open chunk
        clock.t += 1.5
        rec.write("/a", 3, {"i": 3})  # the interval has passed: this write flushes
        assert [m.payload["i"] for m in read_messages(path)] == [0, 1, 2, 3]
        rec.write("/a", 4, {"i": 4})
        clock.t += 0.5
        assert not rec.poll()
        assert len(list(read_messages(path))) == 4
        clock.t += 0.6
        assert rec.poll()
        assert not rec.poll()  # nothing pending any more
        assert len(list(read_messages(path))) == 5
        assert not Recording(path).complete
        assert rec.flush_count == 2
    assert Recording(path).complete


def test_count_and_size_bounds_flush(tmp_path: Path) -> None:
    path = tmp_path / "count.mcap"
    with Recorder(path, flush_interval_s=None, flush_every_messages=5) as rec:
        rec.register("/a", "T", {"type": "object"})
        for i in range(12):
            rec.write("/a", i, {"i": i})
        assert len(list(read_messages(path))) == 10
    path = tmp_path / "bytes.mcap"
    with Recorder(path, flush_interval_s=None, flush_every_bytes=1000) as rec:
        rec.register("/a", "T", {"type": "object"})
        for i in range(10):
            rec.write("/a", i, {"i": i, "pad": "y" * 290})  # about 310 bytes each
        assert len(list(read_messages(path))) == 8  # flushed after messages 4 and 8
    path = tmp_path / "chunk.mcap"
    with Recorder(path, flush_interval_s=None, chunk_size=1024) as rec:
        rec.register("/a", "T", {"type": "object"})
        for i in range(40):
            rec.write("/a", i, {"i": i, "pad": "z" * 200})
        readable = len(list(read_messages(path)))
        assert 30 <= readable < 40  # closed chunks reach the file by size alone


def test_writes_from_several_threads(tmp_path: Path) -> None:
    path = tmp_path / "threads.mcap"
    with Recorder(path, chunk_size=8 * 1024, background_flush=True, flush_interval_s=0.01) as rec:
        for k in range(4):
            rec.register(f"/t{k}", "T", {"type": "object"})

        def work(k: int) -> None:
            for i in range(400):
                rec.write(f"/t{k}", i, {"k": k, "i": i})

        threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    msgs = list(read_messages(path))
    assert len(msgs) == 1600
    for k in range(4):
        mine = [m for m in msgs if m.topic == f"/t{k}"]
        assert [m.payload["i"] for m in mine] == list(range(400))
        assert [m.sequence for m in mine] == list(range(400))


# ----------------------------------------------------------------------------- a real kill

_WRITER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from replay.recorder import Recorder

    path, side, background = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
    rec = Recorder(path, flush_interval_s=0.2, background_flush=background,
                   metadata={"scenario": {"name": "kill-test"}})
    rec.register("/uav1/solve", "skein.test.Solve", {"type": "object"})
    with open(side, "w") as log:
        i = 0
        while True:
            t = time.monotonic_ns()
            x = np.random.default_rng(i).standard_normal(250)  # about 5 KB of JSON
            rec.write("/uav1/solve", t, {"i": i, "x": x, "nan": float("nan")})
            log.write(f"{i} {t}\\n")
            log.flush()
            i += 1
            if background and i == 40:
                log.write("idle\\n")
                log.flush()
                time.sleep(120)
            time.sleep(0.002)
    """
)


def _start_writer(tmp_path: Path, background: bool) -> tuple[subprocess.Popen[bytes], Path, Path]:
    path = tmp_path / "killed.mcap"
    side = tmp_path / "written.txt"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path), str(side), "1" if background else "0"],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    return proc, path, side


def _wait_for(side: Path, proc: subprocess.Popen[bytes], predicate: Any, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = side.read_text() if side.exists() else ""
        if predicate(text):
            return text
        if proc.poll() is not None:
            raise AssertionError(f"writer exited early: {proc.stderr.read().decode()}")  # type: ignore[union-attr]
        time.sleep(0.02)
    raise AssertionError("writer did not get going in time")


def _kill(proc: subprocess.Popen[bytes]) -> int:
    kill_ns = time.monotonic_ns()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert proc.stderr is not None
    proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    return kill_ns


def _logged(text: str) -> list[tuple[int, int]]:
    """(counter, log time) of every message the writer finished writing."""
    lines = text.split("\n")[:-1]  # a last line without newline was cut by the kill
    return [(int(a), int(b)) for a, b in (ln.split() for ln in lines if ln != "idle")]


@pytest.mark.integration
def test_sigkill_keeps_every_message_older_than_one_second(tmp_path: Path) -> None:
    proc, path, side = _start_writer(tmp_path, background=False)
    try:
        _wait_for(side, proc, lambda text: text.count("\n") >= 20, timeout_s=30)
        time.sleep(2.0)
    finally:
        kill_ns = _kill(proc)
    logged = _logged(side.read_text())
    old = [(i, t) for i, t in logged if t < kill_ns - 1_000_000_000]
    assert len(old) > 100  # the writer really ran for a while before the last second

    rec = Recording(path)
    assert not rec.complete
    got = list(rec.messages())
    counters = [m.payload["i"] for m in got]
    assert counters == list(range(len(got)))  # a gap-free prefix of what was written
    assert len(got) >= len(old)
    by_counter = {m.payload["i"]: m for m in got}
    for i, t in old:
        m = by_counter[i]
        assert m.log_time_ns == t
        x = np.random.default_rng(i).standard_normal(250)
        assert np.array_equal(np.array(m.payload["x"]).view(np.uint64), x.view(np.uint64))
        assert math.isnan(m.payload["nan"])
    assert rec.metadata()["scenario"] == {"name": "kill-test"}
    s = rec.summary()
    assert s.message_count == len(got) and not s.complete and s.stop_reason is not None


@pytest.mark.integration
def test_background_flush_saves_an_idle_writer(tmp_path: Path) -> None:
    proc, path, side = _start_writer(tmp_path, background=True)
    try:
        _wait_for(side, proc, lambda text: "idle\n" in text, timeout_s=30)
        time.sleep(1.0)  # the writer now sleeps; only its flush thread runs
    finally:
        _kill(proc)
    logged = _logged(side.read_text())
    assert len(logged) == 40
    got = list(read_messages(path))
    assert [m.payload["i"] for m in got] == list(range(40))
    assert [m.log_time_ns for m in got] == [t for _, t in logged]
