"""Issue 15's faults at random moments of a simulated scan: SIGTERM, SIGINT once and twice (a
real ``aracmm scan`` process), a full disk (in-process). Each time the journal holds every
point measured before the fault, the command says once how to resume, and the resumed scan's
outputs equal an uninterrupted scan's within one step of the arm. (A lost link at a random
moment: tests/test_scan_sim.py.) Seeded; no wall-clock assertions."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from aracmm.cli import main_group
from aracmm.config import load_model
from aracmm.procedures.scan_files import Journal, output_paths

GRID = ["--corner", "300", "-20", "40", "--rows", "3", "--cols", "3", "--pitch", "6"]
N = 9


def run(*args: str):
    r = CliRunner().invoke(main_group, list(args))
    return r.exit_code, r.stdout, r.stderr


def one_step_mm() -> float:
    """An upper bound of how far one step of any joint moves the ball (mm): the largest angle
    of a step times the arm's reach."""
    model = load_model()
    rad = max(np.radians(j.deg_per_step) for j in model.joints)
    reach = sum(abs(j.a_mm) + abs(j.d_mm) for j in model.joints) + float(
        np.linalg.norm(model.probe.tool_mm())
    )
    return float(rad * reach)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict[tuple[int, int], np.ndarray]:
    """The ball centres of an uninterrupted scan."""
    out = tmp_path_factory.mktemp("ref") / "ref.stl"
    code, _, err = run("scan", *GRID, "-o", str(out))
    assert code == 0, err
    return centres(output_paths(out)["csv"])


def centres(csv: Path) -> dict[tuple[int, int], np.ndarray]:
    out = {}
    for row in csv.read_text().splitlines()[1:]:
        c = row.split(",")
        assert c[2] == "ok", row
        out[(int(c[0]), int(c[1]))] = np.array([float(v) for v in c[6:9]])
    return out


def records(jp: Path) -> int:
    try:
        return max(0, len(jp.read_bytes().split(b"\n")) - 2)
    except OSError:
        return 0


def assert_resumes_to(reference, out: Path, saved: list) -> None:
    jp = output_paths(out)["journal"]
    kept = Journal.open(jp).records
    assert [(r.i, r.k, r.centre) for r in kept[: len(saved)]] == saved  # nothing lost
    code, _, err = run("scan", "--resume", str(jp))
    assert code == 0, err
    got = centres(output_paths(out)["csv"])
    assert got.keys() == reference.keys()
    worst = max(float(np.linalg.norm(got[p] - reference[p])) for p in got)
    assert worst <= one_step_mm(), worst


def scan_process(out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "aracmm", "scan", *GRID, "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # Python turns SIGINT into KeyboardInterrupt only if it is not ignored at start (it
        # is, for a background job of a non-interactive shell)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


@pytest.mark.parametrize(
    ("name", "signals", "seed"),
    [
        ("sigterm", [signal.SIGTERM], 1),
        ("sigint", [signal.SIGINT], 2),
        ("sigint-twice", [signal.SIGINT, signal.SIGINT], 3),
    ],
)
def test_a_signal_mid_scan_keeps_the_journal_and_resumes(tmp_path, reference, name, signals, seed):
    rng = np.random.default_rng(seed)
    after = int(rng.integers(1, N - 1))  # signal once this many points are on disk
    out = tmp_path / f"{name}.stl"
    jp = output_paths(out)["journal"]
    proc = scan_process(out)
    try:
        while records(jp) < after and proc.poll() is None:
            time.sleep(0.01)
        saved = [(r.i, r.k, r.centre) for r in Journal.open(jp).records]
        for s in signals:
            proc.send_signal(s)
            time.sleep(0.02)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 2, err
    assert "Traceback" not in err and "Aborted" not in err
    assert err.count("resume with aracmm scan --resume") == 1, err
    assert len(saved) >= after
    assert_resumes_to(reference, out, saved)


def test_a_full_disk_at_a_random_moment(tmp_path, reference, monkeypatch):
    rng = np.random.default_rng(4)
    n_ok = int(rng.integers(1, N - 1))  # journal appends that still fit
    out = tmp_path / "full.stl"
    real = os.write
    seen = {"n": 0}

    def write(fd, data):
        if os.path.basename(os.readlink(f"/proc/self/fd/{fd}")) == "full.journal.jsonl":
            seen["n"] += 1
            if seen["n"] > 1 + n_ok:  # the header, then n_ok points
                raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    if not Path("/proc/self/fd").is_dir():
        pytest.skip("needs /proc")
    monkeypatch.setattr(os, "write", write)
    code, _, err = run("scan", *GRID, "-o", str(out))
    monkeypatch.undo()
    assert code == 2 and "No space left on device" in err and "retracted" in err, err
    assert err.count("resume with") == 1
    saved = [(r.i, r.k, r.centre) for r in Journal.open(output_paths(out)["journal"]).records]
    assert len(saved) == n_ok
    report = not output_paths(out)["report"].exists()
    assert report  # nothing half written
    assert_resumes_to(reference, out, saved)
    assert json.loads(output_paths(out)["report"].read_text())["counts"]["ok"] == N
