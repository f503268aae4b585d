"""``aracmm status``, ``aracmm home`` and ``aracmm sim --pty``: talking to an arm.

Every command that talks to an arm takes ``--port`` (:func:`port_option`): a device
(``/dev/ttyACM0``), any pyserial URL (``socket://host:port``, ``spy:///dev/ttyACM0``) or the
simulator (``sim://?world=configs/sim/wing.toml&errors=realistic&seed=1``); the default is
``$ARACMM_PORT``, else ``sim://`` (the simulator with its default world, the wing).
"""

from __future__ import annotations

import os
import sys
import urllib.parse
from pathlib import Path
from typing import Any

import click
import numpy as np

from aracmm import kinematics as K
from aracmm.cli._common import echo_json, main_group, usage_error
from aracmm.cli.kin import config_option
from aracmm.config import data_path, default_config_path, load_model
from aracmm.link.protocol import Code, State, StatusFlags
from aracmm.ports import open_arm

DEFAULT_PORT = "sim://"


def _checked_port(ctx: click.Context, param: click.Parameter, value: str) -> str:
    """An empty ``--port`` or ``$ARACMM_PORT`` is an error (an unset variable in a script must
    not silently mean the simulator)."""
    source = ctx.get_parameter_source(param.name or "port")
    env = os.environ.get("ARACMM_PORT")
    if source is not None and source.name == "DEFAULT" and env is not None and not env.strip():
        raise usage_error(
            "$ARACMM_PORT is set but empty: set it to a port (sim:// for the simulator) or unset it"
        )
    if not value.strip():
        raise usage_error(
            "--port is empty: give a device (/dev/ttyACM0), a pyserial URL, or sim:// for the"
            " simulator"
        )
    return value


def port_option(f: Any) -> Any:
    """``--port URL`` (default ``$ARACMM_PORT``, else the simulator; empty: an error)."""
    return click.option(
        "--port",
        "port",
        envvar="ARACMM_PORT",
        default=DEFAULT_PORT,
        show_default=True,
        callback=_checked_port,
        help="Serial device or pyserial URL of the arm (/dev/ttyACM0, socket://h:p, spy://...,"
        " sim://?world=...). Default: $ARACMM_PORT, else the simulator.",
    )(f)


def _flags(f: StatusFlags) -> list[str]:
    return [n.name.lower() for n in StatusFlags if n.name and f & n]


@main_group.command("status")
@port_option
@config_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def status_cmd(port: str, config_path: str | None, as_json: bool) -> None:
    """Show the board: firmware, state, joint positions, alarms and link statistics.

    Read-only: the board's configuration is compared, not changed.

    Example: aracmm status --port /dev/ttyACM0 --json
    """
    with open_arm(port, load_model(config_path), configure=None) as arm:
        st = arm.status()
        info = arm.info
        assert info is not None
        pose = K.fk(arm.kin, np.radians(np.array(st.joints_deg))[None])[0]
        out = {
            "port": port,
            "firmware": info.firmware,
            "protocol_version": info.protocol_version,
            "boot_id": info.boot_id,
            "reset_on_open": info.reset_seen,
            "queue_size": info.queue_size,
            "rx_window": info.rx_window,
            "config_hash": f"0x{st.config_hash:08X}",
            "config_matches": st.config_hash == arm.config.hash(),
            "state": st.state.name,
            "flags": _flags(st.flags),
            "homed": st.homed,
            "halt": None
            if st.halt_code is Code.OK
            else {"code": st.halt_code.name, "detail": st.halt_detail, "message": st.halt_message},
            "joints_deg": list(st.joints_deg),
            "steps": list(st.steps),
            "tool_xyz_mm": pose[:3, 3].tolist() if st.homed else None,
            "uptime_ms": st.uptime_ms,
            "link": arm.stats.as_dict(),
        }
        if as_json:
            echo_json(out)
            return
        click.echo(
            f"board      firmware {info.firmware}, protocol {info.protocol_version},"
            f" boot id {info.boot_id}, up {st.uptime_ms / 1000:.1f} s"
        )
        click.echo(f"port       {port}")
        cfg = "matches the host" if out["config_matches"] else "DIFFERS from the host"
        click.echo(f"config     hash {out['config_hash']} ({cfg})")
        click.echo(f"state      {st.state.name}  [{', '.join(_flags(st.flags))}]")
        if out["halt"]:
            click.echo(f"halt       {st.halt_message}")
        click.echo(
            "joints     "
            + "  ".join(f"J{j + 1} {v:9.3f}" for j, v in enumerate(st.joints_deg))
            + "  deg"
        )
        click.echo("steps      " + "  ".join(f"J{j + 1} {v:9d}" for j, v in enumerate(st.steps)))
        if not st.homed:
            click.echo("           (not homed: positions are not referenced; run aracmm home)")
        s = arm.stats
        click.echo(
            f"link       {s.frames_sent} frames sent, {s.frames_received} received,"
            f" {s.resends} resends, {s.crc_errors} CRC errors, {s.naks} NAKs,"
            f" RTT {s.rtt_mean_ms:.2f} ms mean"
        )


@main_group.command("home")
@port_option
@config_option
@click.option("--no-rest", is_flag=True, help="Stay next to the switches (do not go to rest).")
@click.option("--allow-disable", is_flag=True, help="May disable the motors to reconfigure.")
@click.option(
    "--rezero",
    is_flag=True,
    help="Then re-reference the calibrated joint zeros on the config's reference sphere and"
    " write them into the config (as aracmm calibrate --rezero --write).",
)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def home_cmd(
    port: str,
    config_path: str | None,
    no_rest: bool,
    allow_disable: bool,
    rezero: bool,
    as_json: bool,
) -> None:
    """Configure the board if needed, clear it if it is halted, enable the motors, home every
    joint against its limit switch, then move to the rest pose.

    Example: aracmm home --port /dev/ttyACM0
    """
    from aracmm import motion  # here: status and clear need no motion planning
    from aracmm.cli.calibrate import home_rezero, rezero_plan

    config = Path(config_path) if config_path else default_config_path()
    model = load_model(config)
    planned = rezero_plan(model, config) if rezero else None  # checked before anything moves
    with open_arm(port, model, allow_disable=allow_disable) as arm:
        if arm.status().state is State.HALTED:
            arm.clear()  # a stop, a missed touch or an alarm before: home clears it
        arm.enable()
        steps = arm.home()
        if not no_rest:
            q = K.steps_to_angles(arm.kin, steps[None])[0]
            steps = arm.run(motion.plan_joint_move(arm.model, q, arm.kin.q_rest))
        q_deg = np.degrees(K.steps_to_angles(arm.kin, steps[None])[0])
        extra = home_rezero(arm, config, planned) if planned is not None else None
        if as_json:
            out = {"steps": steps, "joints_deg": q_deg, "link": arm.stats.as_dict()}
            echo_json({**out, "rezero": extra} if extra is not None else out)
        else:
            click.echo("homed; joints " + " ".join(f"{v:.3f}" for v in q_deg) + " deg")
            if extra is not None:
                click.echo(extra["summary"])


@main_group.command("clear")
@port_option
@config_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def clear_cmd(port: str, config_path: str | None, as_json: bool) -> None:
    """Clear a halted board so that it accepts motion again; moves nothing.

    A board halts after a stop (Ctrl-C), a probe contact it did not expect, a search without
    contact or an alarm, and then refuses every motion until cleared. This command clears it
    and says why it was halted; `aracmm home` clears it too before homing.

    Example: aracmm clear --port /dev/ttyACM0
    """
    with open_arm(port, load_model(config_path), configure=None) as arm:
        st = arm.status()
        halted = st.state is State.HALTED
        why = st.halt_message if halted and st.halt_code is not Code.OK else None
        if halted:
            arm.clear()
        after = arm.status()
        if as_json:
            echo_json(
                {"was_halted": halted, "halt": why, "state": after.state.name, "homed": after.homed}
            )
            return
        if not halted:
            click.echo(f"not halted (state {after.state.name}): nothing to clear")
            return
        click.echo(f"cleared (it was halted: {why or 'stopped'}); state {after.state.name}")
        if not after.homed:
            click.echo("not homed: run aracmm home before measuring")


@main_group.command("sim")
@click.option("--pty", "use_pty", is_flag=True, required=True, help="Serve on a pseudo-terminal.")
@click.option(
    "--world",
    default="wing",
    show_default=True,
    help="World file, or a name in configs/sim ("
    + ", ".join(sorted(p.stem for p in data_path("sim").glob("*.toml")))
    + ").",
)
@click.option(
    "--errors", default=None, help="Error preset (ideal, realistic); default: the world's."
)
@click.option("--seed", type=int, default=None, help="Seed of the true arm's errors.")
@click.option(
    "--faults", default="", help="Fault parameters as in sim:// URLs, e.g. 'corrupt=0.01'."
)
@config_option
def sim_cmd(
    use_pty: bool,
    world: str,
    errors: str | None,
    seed: int | None,
    faults: str,
    config_path: str | None,
) -> None:
    """Serve the simulated board on a pseudo-terminal until interrupted.

    The first line printed is the terminal's path; open it like a Mega's port, e.g.
    ``aracmm status --port /dev/pts/5``.

    Example: aracmm sim --pty --world sphere --errors realistic
    """
    from aracmm.sim.port import make_link, parse_sim_url
    from aracmm.sim.pty import PtyServer

    params = {"world": world}
    if errors:
        params["errors"] = errors
    if seed is not None:
        params["seed"] = str(seed)
    if config_path:
        params["config"] = config_path
    query = urllib.parse.urlencode(params)
    if faults:
        query += "&" + faults.strip("&?")
    link = make_link(parse_sim_url("sim://?" + query))
    server = PtyServer(link)
    click.echo(server.path)
    sys.stdout.flush()
    try:
        server.serve()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
