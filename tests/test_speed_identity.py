"""The speed work of issue 20 changed no result: two small scans on the simulator produce the
same outputs, byte for byte, as the code before it.

The digests below were recorded by running exactly these scans on the commit before the speed
work (211c05c). What is digested: the STL, both PLYs and the CSV as bytes; the journal and the
report as parsed JSON with only what cannot repeat removed (:data:`UNREPEATABLE`: the absolute
path of the config, the wall-clock time, the link's statistics and the arm's clock, which
follow the wall clock while the board idles). Everything else, every centre and touch to the
last bit, every status and note, the number of lines and segments planned, must be the same.

The ideal world is used because only it repeats: the realistic one's errors evolve with the
board's clock, which idles with the wall clock, so even the code before gives a different scan
on every run.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from aracmm.cli import main_group

#: (port, corner, rows, cols) -> sha256 of the outputs, recorded on 211c05c (before the speed
#: work); re-recorded on 783f2bc, whose outputs were 211c05c's, when the config's digest was
#: left out (the same figures from the code of 783f2bc and of the probe body's model).
RECORDED = {
    (
        "sim://?world=wing&errors=ideal",
        (263, -72, 40),
        4,
        5,
    ): "3008dfc032eb701766b72d550d832be7c188df49a6ddf2eb8612d88105d4c6fb",
    (
        "sim://?world=sphere&errors=ideal",
        (290, -10, 80),
        3,
        3,
    ): "7140596bf77bbddb4cfc7cfbbe8728e73020d602e3d4de95529b1b00a8ba0ab4",
}

#: The README's scan, 20 x 25 points over the wing: recorded on 73b0e1c, an untouched checkout,
#: before the simulator and host speed work of issue 20 part 3 (which it exercises: the
#: lookahead's probe input, the contact queries, the segment checks, over 500 points).
RECORDED_BIG = {
    (
        "sim://?world=wing&errors=ideal",
        (263, -72, 40),
        20,
        25,
    ): "4d51c8b205a8805bdfcfb4c7b4ad9cc49235ac0b08d78b359fc1391470a29848",
}

#: Report and journal fields that are wall-clock or machine-specific. The arm's clock is among
#: them: the simulated board's clock runs on while the host is busy between commands (as a real
#: board's does), so it differs by milliseconds from run to run, and a faster host shortens it;
#: so are the link's statistics (round-trip times; the number of status polls while the host
#: waits). The segment counts stay, under "moves".
UNREPEATABLE = {
    "config",
    # the default config file's digest: it changes when the file does (e.g. the probe's
    # stylus and body keys), which changes no result
    "config_sha256",
    "wall_time_s",
    "link",
    "time_s",
    "arm_time_s",
    "arm_clock_start_s",
}


def _strip(value: object) -> object:
    if isinstance(value, dict):
        return {k: _strip(v) for k, v in value.items() if k not in UNREPEATABLE}
    if isinstance(value, list):
        return [_strip(v) for v in value]
    return value


def outputs_digest(folder: Path, stem: str) -> str:
    """sha256 over the scan's outputs in ``folder`` (see the module's docstring)."""
    h = hashlib.sha256()
    for name in (f"{stem}.stl", f"{stem}.ply", f"{stem}_centres.ply", f"{stem}.csv"):
        h.update(name.encode() + b"\0" + (folder / name).read_bytes())
    for line in (folder / f"{stem}.journal.jsonl").read_text().splitlines():
        h.update(json.dumps(_strip(json.loads(line)), sort_keys=True).encode())
    report = json.loads((folder / f"{stem}.report.json").read_text())
    h.update(json.dumps(_strip(report), sort_keys=True).encode())
    return h.hexdigest()


def scan_digest(
    port: str, corner: tuple[float, float, float], rows: int, cols: int, folder: Path
) -> str:
    """Run a scan at 6 mm pitch into ``folder``; the digest of its outputs."""
    args = [
        "scan", "--corner", *map(str, corner), "--rows", str(rows), "--cols", str(cols),
        "--pitch", "6", "--max-travel", "40", "-o", "s.stl", "--port", port,
    ]  # fmt: skip
    cwd = Path.cwd()
    os.chdir(folder)  # relative output names, as the journal and the report record them
    try:
        r = CliRunner().invoke(main_group, args)
        assert r.exit_code == 0, r.output
        return outputs_digest(folder, "s")
    finally:
        os.chdir(cwd)


@pytest.mark.parametrize("key", list(RECORDED), ids=["wing", "sphere"])
def test_scan_outputs_are_those_of_the_code_before(
    key: tuple[str, tuple[float, float, float], int, int], tmp_path: Path
) -> None:
    assert scan_digest(*key, tmp_path) == RECORDED[key]


@pytest.mark.parametrize("key", list(RECORDED_BIG), ids=["wing_20x25"])
def test_readme_scan_outputs_are_those_of_the_code_before(
    key: tuple[str, tuple[float, float, float], int, int], tmp_path: Path
) -> None:
    assert scan_digest(*key, tmp_path) == RECORDED_BIG[key]
