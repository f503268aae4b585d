"""Issue 15's property tests: random journals (valid, truncated, edited, shuffled) to
``aracmm scan --resume J --outputs-only`` and random bytes to every file reader. The answer is
always the right outputs or one ``aracmm:`` line with exit code 2: never a traceback, never a
point in the outputs that the journal does not hold. Seeded (hypothesis' derandomize)."""

from __future__ import annotations

import json
import math
import random
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aracmm import io
from aracmm.cli import main_group
from aracmm.config import ConfigError, load_model
from aracmm.errors import AracmmError
from aracmm.procedures.scan_files import Journal, output_paths

SETTINGS = settings(
    max_examples=40,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
GRID = ["--corner", "300", "-20", "40", "--rows", "3", "--cols", "2", "--pitch", "6"]


def run(*args: str):
    r = CliRunner().invoke(main_group, list(args))
    return r.exit_code, r.stdout, r.stderr, r.exception


@pytest.fixture(scope="module")
def journal_bytes() -> bytes:
    """The journal of a real 3 x 2 scan on the simulator (with one point measured twice)."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "j.stl"
        code, _, err, _ = run("scan", *GRID, "-o", str(out))
        assert code == 0, err
        raw = output_paths(out)["journal"].read_bytes()
    lines = raw.splitlines(keepends=True)
    return b"".join([*lines, lines[2]])  # a re-measured point: the last record wins


def check_answer(tmp: Path, body: bytes) -> None:
    """Resume ``body`` as a journal with --outputs-only: the right outputs or one line."""
    jp = tmp / "f.journal.jsonl"
    jp.write_bytes(body)
    code, _, err, exc = run("scan", "--resume", str(jp), "--outputs-only", "--force")
    assert "Traceback" not in err
    if code != 0:
        assert code == 2, (code, err, exc)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("aracmm: "), err
        return
    # success: every point of the CSV is the last record of that point in the journal
    records: dict[tuple[int, int], dict] = {}
    # a last line without its newline is torn (docs/scanning.md), dropped even when it parses
    for line in body.split(b"\n")[1:-1]:
        if line.strip():
            try:
                d = json.loads(line)
            except ValueError:
                continue  # the torn last line, dropped
            records[(d["i"], d["k"])] = d
    header = json.loads(body.split(b"\n")[0])
    rows, cols = header["params"]["grid"]["rows"], header["params"]["grid"]["cols"]
    csv = (tmp / "f.csv").read_text().splitlines()[1:]
    assert len(csv) == rows * cols
    for row in csv:
        cells = row.split(",")
        i, k, status = int(cells[0]), int(cells[1]), cells[2]
        rec = records.get((i, k))
        assert status == (rec["status"] if rec else "pending")
        if status == "ok":
            centre = [float(c) for c in cells[6:9]]
            assert np.allclose(centre, rec["centre"], atol=1e-6)
            assert all(math.isfinite(c) for c in centre)
        else:
            assert cells[3] == ""  # no point where none was measured


@SETTINGS
@given(cut=st.integers(min_value=0, max_value=10_000))
def test_truncated_journals(journal_bytes, cut):
    with tempfile.TemporaryDirectory() as d:
        check_answer(Path(d), journal_bytes[: cut % (len(journal_bytes) + 1)])


@SETTINGS
@given(seed=st.integers(min_value=0, max_value=2**32 - 1))
def test_shuffled_journals(journal_bytes, seed):
    rng = random.Random(seed)
    lines = journal_bytes.splitlines(keepends=True)
    body = lines[1:]
    rng.shuffle(body)
    if rng.random() < 0.3:
        lines = body[:1] + [lines[0]] + body[1:]  # the header elsewhere
    else:
        lines = [lines[0], *body]
    with tempfile.TemporaryDirectory() as d:
        check_answer(Path(d), b"".join(lines))


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-5, 10)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner),
    max_leaves=6,
)


def _paths(d, prefix=()):
    if isinstance(d, dict):
        for k, v in d.items():
            yield (*prefix, k)
            yield from _paths(v, (*prefix, k))


@SETTINGS
@given(data=st.data())
def test_edited_journals(journal_bytes, data):
    """A value anywhere in the header or a record replaced by a random JSON value, or a key
    removed."""
    lines = journal_bytes.split(b"\n")[:-1]
    n = data.draw(st.integers(0, len(lines) - 1), label="line")
    doc = json.loads(lines[n])
    paths = list(_paths(doc))
    path = data.draw(st.sampled_from(paths), label="key")
    target = doc
    for key in path[:-1]:
        target = target[key]
    if data.draw(st.booleans(), label="remove"):
        del target[path[-1]]
    else:
        target[path[-1]] = data.draw(JSON_VALUES, label="value")
    lines[n] = json.dumps(doc).encode()  # NaN and Infinity as Python writes them
    with tempfile.TemporaryDirectory() as d:
        check_answer(Path(d), b"\n".join(lines) + b"\n")


@SETTINGS
@given(blob=st.binary(max_size=400), keep_header=st.booleans())
def test_random_bytes_as_a_journal(journal_bytes, blob, keep_header):
    head = journal_bytes.split(b"\n")[0] + b"\n" if keep_header else b""
    with tempfile.TemporaryDirectory() as d:
        check_answer(Path(d), head + blob)


# ------------------------------------------------------------------ every file reader


READERS = {
    "stl": lambda p: io.read_mesh(p),
    "ply": lambda p: io.read_points(p),
    "csv": lambda p: io.read_points(p),
    "xyz": lambda p: io.read_points(p),
    "toml": lambda p: load_model(p),
    "jsonl": lambda p: Journal.open(p, writable=False),
}


@SETTINGS
@given(blob=st.binary(max_size=600), kind=st.sampled_from(sorted(READERS)))
def test_random_bytes_to_every_reader(blob, kind):
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"x.{kind}"
        p.write_bytes(blob)
        try:
            READERS[kind](p)
        except (AracmmError, ConfigError) as exc:
            assert "\n" not in str(exc) and str(exc)


@SETTINGS
@given(blob=st.binary(min_size=1, max_size=300), kind=st.sampled_from(["stl", "ply", "csv"]))
def test_random_bytes_to_the_commands_that_read_files(blob, kind):
    mesh = Path(__file__).resolve().parents[1] / "aracmm" / "data" / "sim" / "meshes"
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / f"x.{kind}"
        p.write_bytes(blob)
        ref = Path(d) / "ref.stl"
        shutil.copy(mesh / "sphere25_post.stl", ref)
        code, _, err, exc = run("chamfer", str(p), str(ref))
        assert "Traceback" not in err
        if code != 0:
            assert code == 2 and err.startswith("aracmm: "), (err, exc)
            assert len(err.strip().splitlines()) == 1
