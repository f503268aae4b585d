"""Start-up of ``aracmm status`` (issue 20): on the simulator it imports the driver and the
simulated board, not the machine contract's motion planning (``aracmm.machine``,
``aracmm.motion``: ``open_arm`` lives in ``aracmm.ports``), the procedures, the comparison code
or their libraries; and it says what the library says about the board."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest

from aracmm.config import data_path, load_model
from aracmm.errors import AracmmError
from aracmm.link.protocol import StatusFlags
from aracmm.machine import open_arm
from aracmm.motion import vernier

#: Not imported by ``aracmm status`` (a name counts with its submodules).
HEAVY = (
    "scipy",
    "trimesh",
    "aracmm.machine",
    "aracmm.motion",
    "aracmm.procedures",
    "aracmm.compare",
    "aracmm.calibration",
)
BAD_WORLD = "sim://?world=no-such-world"
#: run name -> its exit code, stdout, stderr and the heavy modules imported by then
Seen = dict[str, dict[str, object]]

PROBE = """
import json, sys
from click.testing import CliRunner
import aracmm.cli

def heavy():
    return sorted(m for m in sys.modules if any(m == h or m.startswith(h + ".") for h in {heavy}))

runs = {{}}
for name, args in {runs}.items():
    r = CliRunner().invoke(aracmm.cli.main_group, args)
    runs[name] = {{"code": r.exit_code, "out": r.stdout, "err": r.stderr, "heavy": heavy()}}
print(json.dumps(runs))
"""


@pytest.fixture(scope="module")
def config() -> str:
    return str(data_path("ar3.toml"))


@pytest.fixture(scope="module")
def seen(config: str) -> Seen:
    """``status`` (JSON, then text) and a bad world in one fresh interpreter, in that order
    (this one has imported everything already)."""
    runs = {
        "json": ["status", "--port", "sim://", "--config", config, "--json"],
        "text": ["status", "--port", "sim://", "--config", config],
        "bad": ["status", "--port", BAD_WORLD, "--config", config],
    }
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(heavy=repr(HEAVY), runs=repr(runs))],
        capture_output=True, text=True, check=True, timeout=120,
    )  # fmt: skip
    result: Seen = json.loads(out.stdout.splitlines()[-1])
    return result


def test_status_imports_nothing_heavy(seen: Seen) -> None:
    assert [seen[k]["code"] for k in ("json", "text", "bad")] == [0, 0, 2]
    assert seen["json"]["heavy"] == []
    assert seen["text"]["heavy"] == []
    assert seen["bad"]["heavy"] == []  # the error path neither


def test_status_says_what_the_library_says(seen: Seen, config: str) -> None:
    """The same figures as the driver's on a fresh simulated board (the one ``sim://``
    opens), the text shows them, and a bad port is the library's error in one line."""
    with open_arm("sim://", load_model(config), configure=None) as arm:
        st = arm.status()
        info = arm.info
        want_hash = arm.config.hash()
        stats = arm.stats.as_dict()
    out = json.loads(str(seen["json"]["out"]))
    assert out["port"] == "sim://"
    assert (out["firmware"], out["protocol_version"], out["boot_id"]) == (
        info.firmware, info.protocol_version, info.boot_id,
    )  # fmt: skip
    assert (out["queue_size"], out["rx_window"]) == (info.queue_size, info.rx_window)
    assert out["config_hash"] == f"0x{st.config_hash:08X}"
    assert out["config_matches"] is (st.config_hash == want_hash)
    assert out["state"] == st.state.name
    assert out["flags"] == [f.name.lower() for f in StatusFlags if f.name and st.flags & f]
    assert out["homed"] is st.homed is False  # a fresh board: no tool position
    assert out["tool_xyz_mm"] is None and out["halt"] is None
    assert out["joints_deg"] == list(st.joints_deg)
    assert out["steps"] == list(st.steps)
    for key in ("frames_sent", "frames_received", "resends", "crc_errors", "naks"):
        assert out["link"][key] == stats[key], key

    text = str(seen["text"]["out"]).splitlines()
    assert text[0].startswith(f"board      firmware {info.firmware}, protocol ")
    assert text[1] == "port       sim://"
    assert text[3].startswith(f"state      {st.state.name}  [")
    joints = next(ln for ln in text if ln.startswith("joints "))
    assert all(f"J{j + 1} {v:9.3f}" in joints for j, v in enumerate(st.joints_deg))

    with pytest.raises(AracmmError) as exc:
        open_arm(BAD_WORLD, load_model(config))
    assert seen["bad"]["out"] == ""
    assert seen["bad"]["err"] == f"aracmm: {exc.value}\n"


def test_open_arm_is_one_function() -> None:
    """``aracmm.machine.open_arm`` (what the procedures' callers import) is ``aracmm.ports``'s."""
    import aracmm.ports

    assert open_arm is aracmm.ports.open_arm


def test_vernier_increments_in_the_order_of_the_python_loop() -> None:
    """The table built by numpy at import is the one the loop over itertools.product made,
    row for row (the order decides ties in choose_increment)."""
    k = vernier.MAX_STEPS
    want = [c for c in itertools.product(range(-k, k + 1), repeat=6) if any(c)]
    assert vernier._COMBOS.dtype == np.int64
    assert vernier._COMBOS.tolist() == [list(c) for c in want]


def test_data_path_is_the_package_resource() -> None:
    """The package's data directory, as importlib.resources names it."""
    for parts in [("ar3.toml",), ("sim", "wing.toml"), ()]:
        assert data_path(*parts) == Path(str(files("aracmm.data").joinpath(*parts)))
    assert data_path("ar3.toml").is_file()
