"""Issue 15, "no traps, nothing lost": one test per reproduced case (each failed on the main
of before the fix), run against the simulator. Small grids, seeded, no wall-clock assertions.

Not here: the random journals and bytes (tests/test_journal_fuzz.py) and the signals during a
scan in a subprocess (tests/test_scan_faults.py).
"""

from __future__ import annotations

import errno
import functools
import json
import os
import shutil
import stat
import tempfile
from pathlib import Path

import pytest
from click.testing import CliRunner

from aracmm.cli import main_group
from aracmm.config import data_path, load_model, write_probe_qualification
from aracmm.errors import ConfigError
from aracmm.link.arm import Arm
from aracmm.link.protocol import Code, State
from aracmm.procedures import scan as S
from aracmm.procedures.scan_files import Journal, output_paths
from aracmm.sim.port import make_link, parse_sim_url
from aracmm.sim.pty import PtyServer

GRID = ["--corner", "300", "-20", "40", "--rows", "2", "--cols", "2", "--pitch", "6"]
#: a port that cannot be opened: a command that gets as far as opening it fails with this
NOWHERE = "/dev/aracmm-no-such-port"


def run(*args: str, env: dict[str, str] | None = None):
    r = CliRunner().invoke(main_group, list(args), env=env)
    return r.exit_code, r.stdout, r.stderr


def one_line_error(code: int, err: str, needle: str = "") -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("aracmm: "), err
    assert "Traceback" not in err
    assert needle in err, err


# ------------------------------------------------------------------ 1. a halted board


#: the simulator on the pty runs once the host has been quiet this long (s): longer than the
#: default 1 ms, so that a host slowed down by a loaded machine still keeps the queue fed
LOADED_IDLE_S = 0.02


@pytest.fixture
def pty_board():
    """The simulator (a table) on a real pseudo-terminal: it keeps its state between
    commands, as a board does."""
    link = make_link(parse_sim_url("sim://?world=table"))
    with PtyServer(link, idle_s=LOADED_IDLE_S) as server:  # a loaded host still keeps up
        yield server.path


def board_state(port: str) -> State:
    with Arm(port, configure=None, boot_wait_s=0) as arm:
        return arm.status().state


def test_a_missed_touch_does_not_leave_the_board_halted(pty_board):
    code, _, err = run("home", "--port", pty_board)
    assert code == 0, err
    code, _, err = run(
        "probe-point", "--at", "300", "0", "100", "--max-travel", "5", "--port", pty_board
    )
    one_line_error(code, err)
    assert board_state(pty_board) is not State.HALTED
    code, _, err = run("home", "--port", pty_board)
    assert code == 0, err


def test_clear_and_home_clear_a_halted_board(pty_board):
    code, _, err = run("home", "--port", pty_board)
    assert code == 0, err
    with Arm(pty_board, boot_wait_s=0) as arm:
        arm.stop()  # as a Ctrl-C or a kill -9 of another program would leave it
    assert board_state(pty_board) is State.HALTED
    code, out, err = run("clear", "--port", pty_board)
    assert code == 0 and "cleared" in out, err
    assert board_state(pty_board) is not State.HALTED
    code, out, _ = run("clear", "--port", pty_board)
    assert code == 0 and "nothing to clear" in out
    with Arm(pty_board, boot_wait_s=0) as arm:
        arm.stop()
    code, _, err = run("home", "--port", pty_board)
    assert code == 0, err
    assert board_state(pty_board) is State.IDLE


def test_the_halted_message_names_the_command_that_clears():
    assert "aracmm clear" in Code.HALTED.message


# ------------------------------------------------------------------ 2. empty ports


def test_an_empty_port_is_an_error_not_the_simulator():
    code, _, err = run("status", "--port", "")
    one_line_error(code, err, "--port is empty")
    code, _, err = run("status", env={"ARACMM_PORT": ""})
    one_line_error(code, err, "ARACMM_PORT")
    code, _, err = run(*GRID[:0], "scan", *GRID, "--port", " ")
    one_line_error(code, err, "empty")
    with pytest.raises(Exception, match="empty"):
        Arm("", connect=False)


# ------------------------------------------------------------------ 3. output names


def test_output_names_keep_dots_and_refuse_other_suffixes():
    a, b = output_paths("part.v1.stl"), output_paths("part.v2.stl")
    assert str(a["ply"]) == "part.v1.ply" and str(b["csv"]) == "part.v2.csv"
    assert str(output_paths("wing_0.5mm.stl")["ply"]) == "wing_0.5mm.ply"
    assert str(output_paths("d.x/scan.STL")["journal"]) == "d.x/scan.journal.jsonl"
    for bad in ("x.ply", "x", "", ".stl"):
        with pytest.raises(S.ScanError):
            output_paths(bad)


def test_existing_outputs_are_not_overwritten_without_force(tmp_path):
    out = tmp_path / "part.v1.stl"
    code, _, err = run("scan", *GRID, "-o", str(out))
    assert code == 0, err
    before = out.read_bytes()
    (tmp_path / "part.v1.journal.jsonl").rename(tmp_path / "kept.journal.jsonl")
    code, _, err = run("scan", *GRID, "-o", str(out), "--port", NOWHERE)
    one_line_error(code, err, "already exist")
    assert "part.v1.csv" in err and "--force" in err
    assert out.read_bytes() == before
    code, _, err = run("scan", *GRID, "-o", str(out), "--force")
    assert code == 0, err
    code, _, err = run("scan", *GRID, "-o", str(tmp_path / "x.ply"))
    one_line_error(code, err, ".stl")


# ------------------------------------------------------------------ 4. values before the port


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--travel-speed", "500"),
        ("--travel-speed", "inf"),
        ("--fast-speed", "1e9"),
        ("--fast-speed", "150"),
        ("--touch-speed", "200"),
        ("--touch-speed", "0.001"),
        ("--backoff", "1e6"),
        ("--backoff", "50"),
        ("--clearance", "nan"),
        ("--rows", "0"),
    ],
)
def test_bad_values_are_refused_before_the_port_opens(tmp_path, option, value):
    code, _, err = run(
        "scan", *GRID, option, value, "-o", str(tmp_path / "s.stl"), "--port", NOWHERE
    )
    one_line_error(code, err)
    assert NOWHERE not in err  # the value, not the port
    assert list(tmp_path.iterdir()) == []


def test_a_journal_with_bad_values_is_refused_before_the_port_opens(tmp_path):
    st = S.ScanSettings(S.ScanGrid((300.0, -20.0, 40.0), 2, 2, 6.0, 6.0), travel_speed=500.0)
    model = load_model()
    jp = tmp_path / "bad.journal.jsonl"
    Journal.create(jp, S.journal_params(st, {"config": str(model.source), "port": NOWHERE}))
    code, _, err = run("scan", "--resume", str(jp))
    one_line_error(code, err, "--travel-speed 500")


# ------------------------------------------------------------------ 5. the journal after the port


def test_a_bad_port_leaves_no_journal(tmp_path):
    out = tmp_path / "s.stl"
    code, _, err = run("scan", *GRID, "-o", str(out), "--port", NOWHERE)
    one_line_error(code, err, "cannot open port")
    assert "nothing was measured" in err
    assert not output_paths(out)["journal"].exists()
    code, _, err = run("scan", *GRID, "-o", str(out))
    assert code == 0, err


# ------------------------------------------------------------------ 6. outputs without an arm


def test_outputs_only_writes_the_outputs_of_a_journal_without_an_arm(tmp_path):
    out = tmp_path / "full.stl"
    code, _, err = run("scan", *GRID, "-o", str(out))
    assert code == 0, err
    first = {k: output_paths(out)[k].read_bytes() for k in ("stl", "ply", "csv")}
    for k in ("stl", "ply", "csv", "report", "centres_ply"):
        output_paths(out)[k].unlink()
    code, _, err = run(
        "scan", "--resume", str(output_paths(out)["journal"]), "--outputs-only", "--port", NOWHERE
    )
    assert code == 0, err
    for k, v in first.items():
        assert output_paths(out)[k].read_bytes() == v
    rep = json.loads(output_paths(out)["report"].read_text())
    assert rep["outputs_only"] is True and rep["port"] == NOWHERE
    code, _, err = run("scan", "--outputs-only", "-o", str(out))
    one_line_error(code, err, "--outputs-only needs --resume")


def test_a_one_row_scan_still_writes_csv_ply_and_report(tmp_path):
    out = tmp_path / "row.stl"
    grid = ["--corner", "300", "-20", "40", "--rows", "3", "--cols", "1", "--pitch", "6"]
    code, text, err = run("scan", *grid, "-o", str(out))
    assert code == 0, err
    assert "no STL" in text
    p = output_paths(out)
    assert not p["stl"].exists()
    assert p["csv"].read_text().count(",ok,") == 3
    assert p["ply"].exists() and p["report"].exists()


def test_a_link_failure_after_the_last_point_keeps_the_outputs(tmp_path, monkeypatch):
    from aracmm.link.errors import LinkLostError

    real = S.run_job

    def then_lost(*a, **kw):
        real(*a, **kw)  # every point measured and journaled ...
        raise LinkLostError("the link was lost")  # ... then the final retract fails

    monkeypatch.setattr(S, "run_job", then_lost)
    out = tmp_path / "s.stl"
    code, _, err = run("scan", *GRID, "-o", str(out))
    one_line_error(code, err, "the outputs are written")
    assert out.exists() and output_paths(out)["csv"].exists()


# ------------------------------------------------------------------ 7. what a resume checks


@functools.cache
def half_way_s() -> float:
    """The board's clock half way through the 2 x 2 scan (after homing and the first point)."""
    with tempfile.TemporaryDirectory() as d:
        code, _, err = run("scan", *GRID, "-o", str(Path(d) / "t.stl"))
        assert code == 0, err
        rep = json.loads((Path(d) / "t.report.json").read_text())
    return float(rep["arm_clock_start_s"] + 0.5 * rep["arm_time_s"])


def interrupted_scan(tmp_path: Path, *extra: str, port: str = "sim://?world=wing") -> Path:
    """A 2 x 2 scan whose link is lost half way; returns its journal."""
    out = tmp_path / "s.stl"
    lost = f"{port}&lose_after_s={half_way_s():.3f}"
    code, _, err = run("scan", *GRID, "-o", str(out), *extra, "--port", lost)
    assert code == 2 and "resume with" in err, err
    jp = output_paths(out)["journal"]
    assert 0 < len(Journal.open(jp).records) < 4
    return jp


def test_a_resume_refuses_a_changed_arm_model(tmp_path):
    cfg = tmp_path / "arm.toml"
    shutil.copy(load_model().source, cfg)
    jp = interrupted_scan(tmp_path, "--config", str(cfg))
    text = cfg.read_text().replace("[probe]", "[probe]\nqualified_tool_mm = [0.3, -0.2, 60.0]")
    cfg.write_text(text)
    code, _, err = run("scan", "--resume", str(jp), "--config", str(cfg), "--port", "sim://")
    one_line_error(code, err, "has changed")


def test_a_resume_refuses_a_changed_world(tmp_path):
    world = tmp_path / "wing.toml"
    src = data_path("sim", "wing.toml").read_text()
    mesh = data_path("sim", "meshes", "naca6409.stl")
    world.write_text(src.replace('"meshes/naca6409.stl"', json.dumps(str(mesh))))
    port = f"sim://?world={world}"
    jp = interrupted_scan(tmp_path, port=port)
    world.write_text(world.read_text() + "\n# moved\n")
    code, _, err = run("scan", "--resume", str(jp))
    one_line_error(code, err, "world")


def test_a_resume_writes_beside_its_journal_and_honours_o(tmp_path, monkeypatch):
    jp = interrupted_scan(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    code, _, err = run("scan", "--resume", str(jp), "--port", "sim://")
    assert code == 0, err
    assert (tmp_path / "s.stl").exists() and list(elsewhere.iterdir()) == []
    rep = json.loads((tmp_path / "s.report.json").read_text())
    assert rep["port"] == "sim://"
    code, _, err = run("scan", "--resume", str(jp), "--outputs-only", "-o", "again.stl")
    assert code == 0, err
    assert (elsewhere / "again.stl").read_bytes() == (tmp_path / "s.stl").read_bytes()


def test_a_journal_in_use_is_locked(tmp_path):
    jp = interrupted_scan(tmp_path)
    held = Journal.open(jp, lock=True)
    try:
        n = len(held.records)
        code, _, err = run("scan", "--resume", str(jp), "--port", "sim://")
        one_line_error(code, err, "in use")
        assert len(Journal.open(jp).records) == n
    finally:
        held.close()
    code, _, err = run("scan", "--resume", str(jp), "--port", "sim://")
    assert code == 0, err


# ------------------------------------------------------------------ 8. damaged journals


def small_journal(tmp_path: Path) -> Path:
    out = tmp_path / "j.stl"
    code, _, err = run("scan", *GRID, "-o", str(out))
    assert code == 0, err
    for k in ("stl", "ply", "csv", "report", "centres_ply"):
        output_paths(out)[k].unlink()
    return output_paths(out)["journal"]


def edit_line(jp: Path, n: int, edit) -> None:
    lines = jp.read_text().splitlines()
    lines[n] = json.dumps(edit(json.loads(lines[n])))
    jp.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    "edit",
    [
        lambda d: {**d, "centre": [float("nan"), 0.0, 0.0]},
        lambda d: {**d, "i": 1.7},
        lambda d: {**d, "k": True},
        lambda d: {**d, "i": 99},
        lambda d: {**d, "status": "great"},
        lambda d: {**d, "centre": None},
        lambda d: {**d, "touches": [[1, 2]]},
        lambda d: [d],
    ],
)
def test_a_damaged_record_is_one_line(tmp_path, edit):
    jp = small_journal(tmp_path)
    edit_line(jp, 2, edit)
    code, _, err = run("scan", "--resume", str(jp), "--outputs-only")
    one_line_error(code, err, str(jp))
    assert not (tmp_path / "j.csv").exists()


@pytest.mark.parametrize(
    "edit",
    [
        lambda h: {**h, "params": {**h["params"], "grid": None}},
        lambda h: {**h, "params": {k: v for k, v in h["params"].items() if k != "cycle"}},
        lambda h: {**h, "params": {**h["params"], "grid": {**h["params"]["grid"], "rows": 1.5}}},
        lambda h: {**h, "params": {**h["params"], "grid": {**h["params"]["grid"], "x": 1}}},
        lambda h: {**h, "params": {**h["params"], "retract": [1, 2]}},
        lambda h: {**h, "params": {**h["params"], "travel_speed": "fast"}},
        lambda h: {**h, "params": {**h["params"], "port": 5}},
        lambda h: {
            **h,
            "params": {**h["params"], "cycle": {**h["params"]["cycle"], "backoff": -1}},
        },
        lambda h: {**h, "params": 7},
        lambda h: {**h, "version": 99},
    ],
)
def test_a_damaged_header_is_one_line_before_the_port(tmp_path, edit):
    jp = small_journal(tmp_path)
    edit_line(jp, 0, edit)
    code, _, err = run("scan", "--resume", str(jp), "--port", NOWHERE)
    one_line_error(code, err, str(jp))
    assert NOWHERE not in err


# ------------------------------------------------------------------ 9. modes follow the umask


def test_outputs_follow_the_umask_and_keep_an_overwritten_mode(tmp_path):
    old = os.umask(0o022)
    try:
        out = tmp_path / "m.stl"
        code, _, err = run("scan", *GRID, "-o", str(out))
        assert code == 0, err
        for k in ("stl", "ply", "csv", "report", "journal"):
            assert stat.S_IMODE(output_paths(out)[k].stat().st_mode) == 0o644, k
        os.chmod(out, 0o640)
        jp = output_paths(out)["journal"]
        code, _, err = run("scan", "--resume", str(jp), "--outputs-only", "--force")
        assert code == 0, err
        assert stat.S_IMODE(out.stat().st_mode) == 0o640
        os.umask(0o077)
        (tmp_path / "n").mkdir()
        code, _, err = run("scan", *GRID, "-o", str(tmp_path / "n" / "m.stl"))
        assert code == 0, err
        assert stat.S_IMODE((tmp_path / "n" / "m.csv").stat().st_mode) == 0o600
    finally:
        os.umask(old)


def test_qualify_keeps_a_shared_configs_mode(tmp_path):
    cfg = tmp_path / "arm.toml"
    shutil.copy(load_model().source, cfg)
    os.chmod(cfg, 0o644)
    write_probe_qualification(cfg, 4.0)
    assert stat.S_IMODE(cfg.stat().st_mode) == 0o644


# ------------------------------------------------------------------ 10. OS errors


def test_empty_and_overlong_output_names(tmp_path):
    code, _, err = run("scan", *GRID, "-o", "", "--port", NOWHERE)
    one_line_error(code, err, "-o")
    code, _, err = run("scan", *GRID, "-o", str(tmp_path / ("x" * 300 + ".stl")), "--port", NOWHERE)
    one_line_error(code, err, "too long")


def _enospc_after(monkeypatch, n: int, path_part: str) -> None:
    """os.write to a file whose name contains ``path_part`` fails (disk full) from the n-th
    call on."""
    real = os.write
    calls = {"n": 0}

    def write(fd, data):
        try:
            name = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            name = ""
        if path_part in name:
            calls["n"] += 1
            if calls["n"] >= n:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(os, "write", write)


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc")
def test_a_full_disk_mid_scan_retracts_and_keeps_the_journal(tmp_path, monkeypatch):
    out = tmp_path / "d.stl"
    _enospc_after(monkeypatch, 4, "d.journal.jsonl")  # the header and 2 points fit
    code, _, err = run("scan", *GRID, "-o", str(out))
    one_line_error(code, err, "No space left on device")
    assert "retracted" in err and err.count("resume with") == 1
    monkeypatch.undo()
    jp = output_paths(out)["journal"]
    assert len(Journal.open(jp).records) == 2
    code, _, err = run("scan", "--resume", str(jp))
    assert code == 0, err


def test_a_full_disk_for_the_outputs_says_how_to_write_them_later(tmp_path, monkeypatch):
    real = os.replace

    def replace(src, dst):
        if str(dst).endswith(".csv"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    out = tmp_path / "f.stl"
    code, _, err = run("scan", *GRID, "-o", str(out))
    one_line_error(code, err, "--outputs-only")
    monkeypatch.undo()
    jp = output_paths(out)["journal"]
    code, _, err = run("scan", "--resume", str(jp), "--outputs-only", "--force")
    assert code == 0, err


def test_an_os_error_anywhere_is_one_line(tmp_path):
    code, _, err = run("chamfer", str(tmp_path), str(tmp_path))
    one_line_error(code, err)


# ------------------------------------------------------------------ 11. (signals: test_scan_faults)


def test_ctrl_c_before_the_first_point_stops_clears_and_says_so(pty_board, monkeypatch, tmp_path):
    from aracmm import machine as M

    real = M.ArmMachine.travel

    def interrupted(self, target, speed):
        raise KeyboardInterrupt  # on the way to the first point

    monkeypatch.setattr(M.ArmMachine, "travel", interrupted)
    code, _, err = run("scan", *GRID, "-o", str(tmp_path / "c.stl"), "--port", pty_board)
    one_line_error(code, err, "interrupted")
    assert "Aborted" not in err
    monkeypatch.setattr(M.ArmMachine, "travel", real)
    assert board_state(pty_board) is not State.HALTED


# ------------------------------------------------------------------ 12. nan, inf, huge


SPHERE = ["asme-test", "sphere", "--center", "300", "0", "60", "--diameter", "25"]
HUGE = ["scan", "--corner", "300", "0", "40", "--rows", "100000", "--cols", "100000"]


@pytest.mark.parametrize(
    "args",
    [
        ["ik", "nan", "0", "200"],
        ["fk", "nan", "0", "0", "0", "0", "0"],
        ["probe-point", "--at", "300", "0", "100", "--standoff", "inf", "--port", NOWHERE],
        [
            "asme-test",
            "sphere",
            "--center",
            "300",
            "0",
            "60",
            "--diameter",
            "25",
            "--azimuth",
            "nan",
            "--port",
            NOWHERE,
        ],
        [
            "scan",
            "--corner",
            "300",
            "0",
            "40",
            "--rows",
            "100000",
            "--cols",
            "100000",
            "--pitch",
            "1",
            "--dry-run",
        ],
        ["scan", *GRID, "--pitch", "1e300", "--dry-run"],
    ],
)
def test_nan_inf_and_huge_values_are_one_line(args):
    code, out, err = run(*args)
    one_line_error(code, err)
    assert out == ""


def test_a_huge_sampling_density_is_refused(tmp_path):
    mesh = data_path("sim", "meshes", "sphere25_post.stl")
    code, _, err = run("chamfer", str(mesh), str(mesh), "--density", "1e5")
    one_line_error(code, err, "--density")


def test_a_config_with_a_vanishing_acceleration_is_refused(tmp_path):
    cfg = tmp_path / "arm.toml"
    text = Path(load_model().source).read_text()
    cfg.write_text(text.replace("max_accel_deg_s2 = 90.0", "max_accel_deg_s2 = 1e-300", 1))
    code, _, err = run("config", "check", str(cfg))
    one_line_error(code, err, "max_accel_deg_s2")


def test_more_configurations_than_reach_is_refused():
    code, _, err = run(
        "asme-test", "point", "--center", "300", "0", "160", "--diameter", "10",
        "--configs", "1000000", "--port", NOWHERE,
    )  # fmt: skip
    one_line_error(code, err, "--configs")


def test_qualify_needs_two_different_spins(tmp_path):
    cfg = tmp_path / "arm.toml"
    shutil.copy(load_model().source, cfg)
    before = cfg.read_bytes()
    code, _, err = run(
        "qualify", "--center", "300", "0", "60", "--diameter", "25", "--spins", "0,0",
        "--config", str(cfg), "--port", "sim://?world=sphere",
    )  # fmt: skip
    one_line_error(code, err, "--spins")
    assert cfg.read_bytes() == before


# ------------------------------------------------------------------ 13. slow touches


def test_a_touch_slower_than_the_arm_can_probe_is_refused_before_moving(tmp_path):
    for speed in ("0.001", "0.01"):
        code, _, err = run("scan", *GRID, "--touch-speed", speed, "--dry-run")
        one_line_error(code, err, "--touch-speed")
    code, _, err = run(
        "probe-point", "--at", "300", "0", "16", "--speed", "0.001", "--port", NOWHERE
    )
    one_line_error(code, err, "--speed")


def test_the_dry_run_and_the_arm_agree_at_the_slowest_touch(tmp_path, monkeypatch):
    """The arm's time is the simulated board's clock, which also runs (as a real arm waits)
    while the host plans the next move: about 1 s of these 24 s here, more on a loaded machine.
    The estimate is within 5 % of the arm's time without that wait, and not above the arm's
    time with it by more than 5 %."""
    from aracmm.sim.board import SimBoard

    waited = [0.0]
    idle = SimBoard.idle

    def counting(self: SimBoard, dt_us: float) -> None:
        if not self.moving and dt_us > 0:
            waited[0] += dt_us * 1e-6
        idle(self, dt_us)

    monkeypatch.setattr(SimBoard, "idle", counting)
    slow = ["--touch-speed", str(S.MIN_PROBE_SPEED_MM_S * 2), "--json"]
    code, out, err = run("scan", *GRID, *slow, "--dry-run", "--expect-z", "17")
    assert code == 0, err
    estimate = json.loads(out)["estimated_arm_time_s"]
    waited[0] = 0.0
    code, out, err = run("scan", *GRID, *slow, "-o", str(tmp_path / "slow.stl"))
    assert code == 0, err
    actual = json.loads(out)["arm_time_s"]
    moving = actual - waited[0]
    assert abs(moving - estimate) < 0.05 * moving, (estimate, actual, moving)
    assert estimate < 1.05 * actual, (estimate, actual)


# ------------------------------------------------------------------ 14. smaller


def test_usage_errors_have_the_prefix():
    for args in (["scan", "--rows", "x"], ["nosuchcommand"], ["status", "--bogus"]):
        code, _, err = run(*args)
        one_line_error(code, err)


def test_a_failed_build_shows_the_compilers_error():
    from aracmm.cli.firmware import build_error

    stderr = (
        "main.cpp: In function 'void loop()':\n"
        "main.cpp:12:5: error: 'foo' was not declared in this scope\n"
        "make: *** [build/main.o] Error 1\n"
    )
    assert build_error(stderr) == "main.cpp:12:5: error: 'foo' was not declared in this scope"
    assert build_error("", "make: *** nothing\n") == "make: *** nothing"


def test_negative_numbers_still_work_as_arguments():
    code, out, err = run("fk", "0", "-90", "1.05", "0", "0", "0")
    assert code == 0 and "tool" in out, err


def test_a_world_files_unknown_key_names_the_simulators_doc(tmp_path):
    from aracmm.sim.world import load_world

    world = tmp_path / "w.toml"
    world.write_text(data_path("sim", "table.toml").read_text() + "\ncolour = 3\n")
    with pytest.raises(ConfigError, match=r"docs/simulator\.md") as info:
        load_world(world)
    assert "ar3.toml" not in str(info.value)
