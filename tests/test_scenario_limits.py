"""Hostile scenario files: each is one line naming the field, exit 2, fast and small.

The attacks go through the real command line (``python -m agent.cli assign|plan``) in a
child process whose peak RSS is read from ``os.wait4``; the loader is also fuzzed.
"""

from __future__ import annotations

import copy
import json
import random
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner import limits
from planner.fields import ScenarioError, describe
from planner.scenario import load_scenario, scenario_from_dict
from planner.scenario_text import parse_json, parse_yaml
from planner.terrain import TerrainError, parse_esri_ascii

REPO = Path(__file__).resolve().parent.parent
PAPER = (REPO / "examples" / "paper-2d.yaml").read_text()
MAX_RSS_BYTES = 200 * 1024 * 1024
TIMEOUT_S = 30.0  # generous: the process takes under a second unloaded (README)

HEAD_3D = ("dimensions: 3\nvehicles: [{id: a, start: [1, 1, 50], v_max: 1, a_max: 1}]\n"
           "waypoints: [{id: w, position: [5, 5, 50]}]\n")


def _bomb() -> str:
    text = 'dimensions: 2\nname: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n'
    prev = "a"
    for name in "bcdefghij":
        text += f"{name}: &{name} [{', '.join([f'*{prev}'] * 9)}]\n"
        prev = name
    return text


def _dem(n: int) -> str:
    return (f"ncols {n}\nnrows {n}\nxllcorner 0\nyllcorner 0\ncellsize 1\n"
            + ("1 " * n + "\n") * n)


def _waypoints(n: int) -> str:
    rows = "".join(f"  - {{id: w{i}, position: [{i % 90}, {i // 90}]}}\n" for i in range(n))
    return ("dimensions: 2\nvehicles: [{id: a, start: [0, 0], v_max: 1, a_max: 1}]\n"
            "waypoints:\n" + rows)


def _planning(**kv: str) -> str:
    body = ", ".join(f"{k}: {v}" for k, v in kv.items())
    return ("dimensions: 2\nvehicles: [{id: a, start: [0, 0], v_max: 1, a_max: 1}]\n"
            f"waypoints: [{{id: w, position: [5, 5]}}]\nplanning: {{{body}}}\n")


def _write_dem(tmp: Path, n: int) -> None:
    (tmp / "big.asc").write_text(_dem(n))


# (name, file name, text, extra set-up, what the one line must contain)
ATTACKS: list[tuple[str, str, str, Callable[[Path], None] | None, str]] = [
    ("alias bomb", "bomb.yaml", _bomb(), None, "aliases (*a) are not allowed"),
    ("deep YAML", "deep.yaml", "dimensions: 2\nname: " + "[" * 100_000 + "]" * 100_000 + "\n",
     None, "nest"),
    ("deep YAML within libyaml", "deep2.yaml", "dimensions: 2\nname: " + "[" * 40 + "]" * 40,
     None, "name[0][0]"),
    ("deep JSON", "deep.json", '{"dimensions": 2, "name": ' + "[" * 100_000 + "]" * 100_000
     + "}", None, "nested more than 16 levels deep"),
    ("400-digit integer", "int400.yaml", PAPER.replace("dt: 1.0", "dt: " + "9" * 400), None,
     "planning.dt: a number of more than 32 characters"),
    ("5000-digit integer", "int5000.yaml", PAPER.replace("dt: 1.0", "dt: " + "9" * 5000), None,
     "planning.dt: a number of more than 32 characters"),
    ("5000-digit JSON integer", "int5000.json",
     json.dumps({"dimensions": 2}).replace("2", "9" * 5000), None, "a number of more than 32"),
    ("31-digit integer", "int31.yaml", PAPER.replace("dt: 1.0", "dt: " + "9" * 31), None,
     "planning.dt: must be within ±1e+09"),
    ("10,000 waypoints", "wp.yaml", _waypoints(10_000), None,
     "waypoints: at most 500 entries allowed"),
    ("10,000 waypoints, JSON", "wp.json",
     json.dumps(yaml.safe_load(_waypoints(10_000))), None,
     "waypoints: at most 500 entries allowed"),
    ("400 x 400 DEM", "dem.yaml", HEAD_3D + "terrain: {file: big.asc, clearance: 1}\n",
     lambda tmp: _write_dem(tmp, 400), "terrain.file: big.asc: 400 × 400 cells, at most"),
    ("DEM outside the folder", "passwd.yaml",
     HEAD_3D + "terrain: {file: ../../../../../../../etc/passwd, clearance: 1}\n", None,
     "terrain.file: a relative path must stay inside the scenario's folder"),
    ("absolute DEM path, not a DEM", "passwd_abs.yaml",
     HEAD_3D + "terrain: {file: /etc/passwd, clearance: 1}\n", None,
     "terrain.file: /etc/passwd:1: unknown header key"),
    ("absolute DEM path, a device", "zero.yaml",
     HEAD_3D + "terrain: {file: /dev/zero, clearance: 1}\n", None, "not a regular file"),
    ("horizon 100000000", "horizon.yaml", _planning(horizon="100000000"), None,
     "planning.horizon: must be <= 200, got 100000000"),
    ("dt 1e-6", "dt.yaml", _planning(dt="1e-6", budget="1e-6"), None,
     "planning.dt: must be >= 0.01, got 1e-06"),
    ("dt 0.000001", "dt.json",
     json.dumps(yaml.safe_load(_planning(dt="0.000001", budget="0.000001"))), None,
     "planning.dt: must be >= 0.01"),
    ("python tag", "tag.yaml", "dimensions: !!python/object/apply:os.system [echo hi]\n", None,
     "dimensions: tags (tag:yaml.org,2002:python/object/apply:os.system) are not allowed"),
    ("file too large", "big.yaml", "# " + "x" * (limits.MAX_FILE_BYTES + 10) + "\n", None,
     "larger than"),
]


# Runs the command as its only child and reports that child's peak RSS: measured from
# pytest directly, a child's ru_maxrss would include the pytest image it was forked from.
_LAUNCHER = """
import resource, subprocess, sys
code = subprocess.call(sys.argv[1:], stdout=subprocess.DEVNULL)
print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, flush=True)
sys.exit(code)
"""


def _run_cli_measured(args: list[str]) -> tuple[int, str, float, int]:
    """Exit code, stderr, wall time [s] and peak RSS [bytes] of one CLI run."""
    t0 = time.monotonic()
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _LAUNCHER, sys.executable, "-m", "agent.cli", *args],
            cwd=REPO, capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"{args} still running after {TIMEOUT_S} s") from None
    rss_kib = int(proc.stdout.strip().splitlines()[-1])
    return proc.returncode, proc.stderr, time.monotonic() - t0, rss_kib * 1024


# Every attack through `skein assign`; `skein plan` (same loader) repeats a few.
_PLAN_TOO = ("alias bomb", "horizon 100000000", "dt 1e-6", "10,000 waypoints", "400 x 400 DEM")
CLI_CASES = [("assign", *a) for a in ATTACKS] + [("plan", *a) for a in ATTACKS
                                                 if a[0] in _PLAN_TOO]


@pytest.mark.integration
@pytest.mark.parametrize(("command", "name", "file", "text", "setup", "expected"), CLI_CASES,
                         ids=[f"{c[0]}-{c[1]}" for c in CLI_CASES])
def test_hostile_file_is_one_line_exit_2_bounded(
    tmp_path: Path, command: str, name: str, file: str, text: str,
    setup: Callable[[Path], None] | None, expected: str,
) -> None:
    path = tmp_path / file
    path.write_text(text)
    if setup is not None:
        setup(tmp_path)
    args = [command, str(path)] + (["--out", str(tmp_path / "out.json")]
                                   if command == "plan" else [])
    code, err, wall, rss = _run_cli_measured(args)
    lines = err.splitlines()
    assert code == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and expected in lines[0], lines[0]
    assert "root:" not in err  # never a byte of a file that is not a scenario
    assert 0 < rss < MAX_RSS_BYTES, rss
    assert wall < TIMEOUT_S
    assert not (tmp_path / "out.json").exists()


def test_limits_are_in_the_readme() -> None:
    readme = (REPO / "README.md").read_text()
    for value in (limits.MAX_VEHICLES, limits.MAX_WAYPOINTS, limits.MAX_OBSTACLES,
                  limits.MAX_HORIZON, limits.MAX_SCALARS, limits.MAX_DEPTH):
        assert f"{value:,}" in readme or str(value) in readme, value
    assert "aliases" in readme


# ---- units -------------------------------------------------------------------------------


def test_describe_is_bounded_on_huge_values() -> None:
    huge: list[Any] = ["lol"] * 10
    for _ in range(7):
        huge = [huge] * 10  # 10^8 leaves, shared: repr would never finish
    t0 = time.perf_counter()
    text = describe(huge)
    assert len(text) <= 60 and time.perf_counter() - t0 < 0.5
    assert len(describe(10 ** 400)) <= 60


def test_yaml_numbers_and_dates() -> None:
    data = parse_yaml("a: 1e-6\nb: -2E+3\nc: 2001-13-45\nd: 1_000\ne: '1e-6'\n", "x")
    assert data == {"a": 1e-6, "b": -2000.0, "c": "2001-13-45", "d": 1000, "e": "1e-6"}


def test_anchors_without_aliases_are_fine() -> None:
    assert parse_yaml("a: &x 1\nb: 2\n", "x") == {"a": 1, "b": 2}


@pytest.mark.parametrize(("text", "message"), [
    ("a: [1, *x]\n", "a[1]: aliases (*x) are not allowed"),
    ("a: &x [1]\nb: *x\n", "b: aliases (*x) are not allowed"),
    ("a: &x {k: 1}\nb: {<<: *x}\n", "b.<<: aliases"),
    ("a: !!binary aGk=\n", "a: tags"),
    ("a: !!int nope\n", "a: tags"),
    ("a: !custom 1\n", "a: tags (!custom)"),
    ("a: " + "x" * 2000 + "\n", "a: a value longer than 1024"),
    ("a: [" + ", ".join(["1"] * (limits.MAX_SCALARS + 1)) + "]\n",
     "a[29999]: the file holds more than 30000 values"),
    ("? [1, 2]\n: 3\n", "not valid YAML"),
    ("a: 1\n---\nb: 2\n", "not valid YAML"),
])
def test_yaml_refusals(text: str, message: str) -> None:
    with pytest.raises(ScenarioError) as info:
        parse_yaml(text, "f.yaml")
    assert message in str(info.value) and "\n" not in str(info.value)


def test_json_refusals() -> None:
    with pytest.raises(ScenarioError, match="a number of more than 32"):
        parse_json('{"a": 1.' + "5" * 40 + "}", "f.json")
    with pytest.raises(ScenarioError, match=r"^a\[0\]\[0\].*nested more than 16"):
        parse_json('{"a": ' + "[" * 20 + "]" * 20 + "}", "f.json")
    assert parse_json('{"a": [1, 2.5]}', "f.json") == {"a": [1, 2.5]}


def _scenario_3d(tmp: Path, terrain: str) -> Path:
    path = tmp / "s.yaml"
    path.write_text(HEAD_3D + f"terrain: {{{terrain}, clearance: 1}}\n")
    return path


def test_dem_inside_the_folder_and_absolute_paths(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "g.asc").write_text(_dem(3))
    s = load_scenario(_scenario_3d(tmp_path, "file: sub/g.asc"))
    assert s.terrain is not None and s.terrain.cell_count == 9
    s = load_scenario(_scenario_3d(tmp_path, f"file: {tmp_path / 'sub' / 'g.asc'}"))
    assert s.terrain is not None
    outside = tmp_path.parent / f"{tmp_path.name}-out.asc"
    outside.write_text(_dem(3))
    try:
        (tmp_path / "link.asc").symlink_to(outside)
        for rel in (f"../{outside.name}", "link.asc"):
            with pytest.raises(ScenarioError, match="must stay inside the scenario's folder"):
                load_scenario(_scenario_3d(tmp_path, f"file: {rel}"))
    finally:
        outside.unlink()


def test_dem_errors_never_quote_the_file(tmp_path: Path) -> None:
    (tmp_path / "g.asc").write_text("secret-words here\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(_scenario_3d(tmp_path, "file: g.asc"))
    assert str(info.value) == "terrain.file: g.asc:1: unknown header key"
    with pytest.raises(TerrainError) as t_info:
        parse_esri_ascii("secret-words here\n", source="g")
    assert "secret-words" in str(t_info.value)  # the DEM reader's own message quotes it
    assert "secret-words" not in t_info.value.without_quote


@pytest.mark.parametrize(("path", "value", "message"), [
    ("vehicles", [{"id": f"v{i}", "start": [0, i], "v_max": 1, "a_max": 1}
                  for i in range(limits.MAX_VEHICLES + 1)],
     "vehicles: at most 64 entries allowed, got 65"),
    ("obstacles", [{"min": [10, i * 3], "max": [11, i * 3 + 1]}
                   for i in range(limits.MAX_OBSTACLES + 1)], "obstacles: at most 1000"),
    ("planning", {"horizon": 201}, "planning.horizon: must be <= 200"),
    ("planning", {"dt": 61, "budget": 1}, "planning.dt: must be <= 60"),
    ("planning", {"max_steps": 10 ** 6}, "planning.max_steps: must be <= 100000"),
    ("planning", {"speed_sides": 65}, "planning.speed_sides: must be <= 64"),
    ("safety_margin", 10 ** 400, "safety_margin: must be within ±1e+09"),
    ("safety_margin", 2e9, "safety_margin: must be within ±1e+09"),
])
def test_caps_in_the_dict(path: str, value: Any, message: str) -> None:
    data = yaml.safe_load(_planning(dt="1.0"))
    data["planning"] = {}
    data[path] = value
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data)
    assert str(info.value).startswith(message), str(info.value)


def test_terrain_boxes_capped_before_they_are_built(tmp_path: Path) -> None:
    rng = random.Random(1)
    rows = "\n".join(" ".join(str(rng.randint(0, 30)) for _ in range(141)) for _ in range(141))
    (tmp_path / "noise.asc").write_text(
        "ncols 141\nnrows 141\nxllcorner 0\nyllcorner 0\ncellsize 1\n" + rows + "\n")
    t0 = time.perf_counter()
    with pytest.raises(ScenarioError) as info:
        load_scenario(_scenario_3d(tmp_path, "file: noise.asc"))
    assert re.match(r"terrain: 1\d{4} boxes after merging, at most 5000 allowed",
                    str(info.value)), str(info.value)
    assert time.perf_counter() - t0 < 10.0  # generous; about 0.1 s (no box is built)


def test_inline_terrain_cells_capped() -> None:
    data = yaml.safe_load(HEAD_3D)
    data["terrain"] = {"heights": [[0.0] * 200] * 101, "cell_size": 1, "origin": [0, 0]}
    with pytest.raises(ScenarioError, match=r"terrain\.heights: at most 20000 cells allowed"):
        scenario_from_dict(data)


# ---- fuzz --------------------------------------------------------------------------------

YAML_ALPHABET = "{}[]:,-&*!|>?'\"#%@`\n\t ab1029.eE+-_~<=xyz\\/"
BASE = yaml.safe_load(_planning(dt="1.0"))
BASE["obstacles"] = [{"id": "o", "min": [2, 2], "max": [3, 3]},
                     {"A": [[-1, 0], [0, -1], [1, 1]], "b": [-10, -10, 30]}]

scalars = (st.none() | st.booleans() | st.integers(-(10 ** 40), 10 ** 40)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(st.text(max_size=8) | st.integers(), inner, max_size=4),
                      max_leaves=20)


def _only_scenario_errors(call: Callable[[], object]) -> None:
    try:
        call()
    except ScenarioError as exc:
        assert "\n" not in str(exc)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text(alphabet=YAML_ALPHABET, max_size=200))
def test_fuzz_yaml_text(text: str) -> None:
    _only_scenario_errors(lambda: scenario_from_dict(parse_yaml(text, "f.yaml")))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.sampled_from(["dimensions", "vehicles", "waypoints", "obstacles", "planning",
                                 "terrain", "weights", "assignment", "safety_margin",
                                 "sensor_range", "min_separation", "name", 0, 1, "id",
                                 "start", "position", "min", "max", "A", "b", "v_max",
                                 "heights", "file", "dt", "horizon"]),
                min_size=1, max_size=4), values)
def test_fuzz_scenario_fields(path: list[str | int], value: Any) -> None:
    """A valid scenario with one field (at a random path) replaced by a random value."""
    data: Any = copy.deepcopy(BASE)
    node = data
    for key in path[:-1]:
        nxt = node.get(key) if isinstance(node, dict) else (
            node[key] if isinstance(node, list) and isinstance(key, int) and key < len(node)
            else None)
        if not isinstance(nxt, dict | list):
            break
        node = nxt
    last = path[-1]
    in_list = isinstance(node, list) and isinstance(last, int) and last < len(node)
    if isinstance(node, dict) or in_list:
        node[last] = value
    text = yaml.safe_dump(data)

    def load() -> None:
        scenario_from_dict(data)
        scenario_from_dict(parse_yaml(text, "f.yaml"))

    _only_scenario_errors(load)
