"""`station config check` fed random bytes, random YAML and cut-off valid files: it never
raises, every error line is `FILE[:LINE[:COL]]: ...`, and a bad file exits non-zero."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from station.cli import build_parser

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted((ROOT / "profiles").glob("*.yaml"))
PARSER = build_parser()  # once: `station config check` exactly as main() runs it, minus the set-up
FUZZ = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# keys the schema knows, so random trees reach the typed checks and not just "unknown key"
KEYS = ["profile", "station", "name", "species", "scan", "step_deg", "views", "settle", "mode",
        "threshold_px", "capture", "lights", "exposure_us", "traits", "leaf_area", "turntable", "url",
        "unit_id", "cameras", "driver", "width", "height", "position_mm", "look_at_mm", "panel",
        "channels", "data_dir", "calibration", "board_squares", "description", "<<"]
SCALARS = (st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True)
           | st.text(max_size=20) | st.sampled_from(["massoniana", "millet", "sim", "socket://h:1", "/dev/x"]))
TREES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4)
                     | st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=8), inner, max_size=5),
                     max_leaves=30)
# what YAML allows beyond plain data: anchors, aliases, tags, complex keys, directives, documents
TRICKS = ["&a [*a]", "!!python/object:os.system echo", "? [a, b]\n: c", "<<: *nope", "x: !!binary '%%'",
          "d: 2001-13-45", "n: !!int abc", "- &x [1, *x]", "%YAML 1.1\n---", "--- a\n--- b", "\t- tab",
          "\x00", "\ufeff", "k: *missing", "a: &l [1, 2]\nb: [*l, *l, *l]", "? |\n  long key\n: v",
          "!custom {a: 1}", "'unterminated", "{a: 1, a: 2}", "[[[[[[[[[[", "key:\tvalue", "\x85\u2028"]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def check(path: Path, data: bytes) -> tuple[int, str, str]:
    path.write_bytes(data)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        args = PARSER.parse_args(["config", "check", str(path)])
        rc = args.func(args)  # an exception here fails the test: it would be a traceback
    out, err = out.getvalue(), err.getvalue()
    if rc == 0:  # the bytes happened to make a valid file
        assert out.startswith(f"{path}: ok") and not err, (out, err)
    else:
        assert rc == 1 and not out, (rc, out)
        line = re.compile(re.escape(str(path)) + r"(:\d+){0,2}: \S")
        lines = err.splitlines()
        assert lines and all(line.match(ln) for ln in lines), err
        assert "Traceback" not in err
    return rc, out, err


@FUZZ
@given(data=st.binary(max_size=3000))
def test_random_bytes(workdir, data):
    check(workdir / "bytes.yaml", data)


@FUZZ
@given(root=st.sampled_from(["profile", "station", "other"]), tree=TREES,
       flow=st.sampled_from([None, True, False]))
def test_random_yaml_trees(workdir, root, tree, flow):
    text = yaml.safe_dump({root: tree}, default_flow_style=flow, allow_unicode=True)
    check(workdir / "tree.yaml", text.encode("utf-8"))


@FUZZ
@given(src=st.sampled_from(SHIPPED), pos=st.floats(0, 1), trick=st.sampled_from(TRICKS),
       indent=st.sampled_from(["", "  ", "    "]))
def test_yaml_tricks_inserted_into_a_valid_file(workdir, src, pos, trick, indent):
    lines = src.read_text().splitlines(keepends=True)
    i = int(pos * len(lines))
    trick = "".join(indent + t + "\n" for t in trick.split("\n"))
    rc, _, _ = check(workdir / "trick.yaml", "".join(lines[:i] + [trick] + lines[i:]).encode("utf-8"))


@FUZZ
@given(src=st.sampled_from(SHIPPED), cut=st.floats(0, 1), flip=st.none() | st.integers(0, 255))
def test_truncated_valid_files(workdir, src, cut, flip):
    data = src.read_bytes()
    n = int(cut * len(data))
    data = data[:n] if flip is None else data[:n] + bytes([flip])
    check(workdir / "cut.yaml", data)


def test_every_fuzz_family_reaches_both_outcomes(workdir):
    """A positive control: the checker under the fuzz says ok to a valid file and refuses
    an obviously broken one, so the properties above are not vacuous."""
    good = SHIPPED[0].read_bytes()
    assert check(workdir / "good.yaml", good)[0] == 0
    assert check(workdir / "bad.yaml", good[: len(good) // 3] + b"\n  : [")[0] == 1
