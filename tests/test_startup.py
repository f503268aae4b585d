"""Start-up (issue 20): the command line imports a command's module only when the command is
used, so ``aracmm --help`` and ``aracmm fk`` do not pay for scipy, trimesh, the comparison code
or the procedures; the table that lists the commands without importing them is the truth."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys

import click
from click.testing import CliRunner

from aracmm.cli import COMMANDS, main_group

HEAVY = ("scipy", "trimesh", "aracmm.compare", "aracmm.procedures", "aracmm.calibration")

PROBE = """
import json, sys
import aracmm.cli
after_import = sorted(m for m in {heavy} if m in sys.modules)
from click.testing import CliRunner
r = CliRunner().invoke(aracmm.cli.main_group, ["--help"])
after_help = sorted(m for m in {heavy} if m in sys.modules)
commands = sorted(m for m in sys.modules if m.startswith("aracmm.cli."))
r2 = CliRunner().invoke(aracmm.cli.main_group, ["fk", "0", "-90", "1.05", "0", "0", "0", "--json"])
after_fk = sorted(m for m in {heavy} if m in sys.modules)
print(json.dumps({{"import": after_import, "help": after_help, "fk": after_fk,
                  "modules_after_help": commands, "codes": [r.exit_code, r2.exit_code],
                  "fk_out": r2.output}}))
"""


def test_import_help_and_fk_import_nothing_heavy() -> None:
    """Checked in a fresh interpreter (this one has imported everything already)."""
    out = subprocess.run(
        [sys.executable, "-c", PROBE.format(heavy=repr(HEAVY))],
        capture_output=True, text=True, check=True, timeout=120,
    )  # fmt: skip
    seen = json.loads(out.stdout.splitlines()[-1])
    assert seen["codes"] == [0, 0]
    assert seen["import"] == [] and seen["help"] == [] and seen["fk"] == []
    assert seen["modules_after_help"] == ["aracmm.cli._common"]  # no command module at all
    assert json.loads(seen["fk_out"])["z"] > 0


def test_the_table_is_the_commands() -> None:
    """Every module of the table registers exactly the table's commands; the listing's text of
    each is the one click makes from the command's own help, at every width click uses."""
    for module in sorted({m for m, _ in COMMANDS.values()}):
        importlib.import_module(module)
    missing = set(main_group.commands) - set(COMMANDS)
    assert not missing, f"add {sorted(missing)} to aracmm.cli.COMMANDS"
    assert set(main_group.commands) == set(COMMANDS)
    for name, (_, short) in COMMANDS.items():
        cmd = main_group.commands[name]
        stand_in = click.Command(name, help=short)
        for limit in range(20, 81):
            assert stand_in.get_short_help_str(limit) == cmd.get_short_help_str(limit), name


def test_group_modules_are_the_listed_ones() -> None:
    for name, (module, _) in COMMANDS.items():
        cmd = main_group.get_command(click.Context(main_group), name)
        assert cmd is not None
        leaf: click.Command | None = cmd
        if isinstance(cmd, click.Group):
            first = cmd.list_commands(click.Context(cmd))[0]
            leaf = cmd.get_command(click.Context(cmd), first)
        assert leaf is not None and leaf.callback is not None
        assert leaf.callback.__module__ == module, name


def test_help_lists_every_command_and_an_unknown_one_is_refused() -> None:
    r = CliRunner().invoke(main_group, ["--help"])
    assert r.exit_code == 0
    listed = [ln.split()[0] for ln in r.output.split("Commands:")[1].splitlines() if ln.strip()]
    assert listed == sorted(COMMANDS)
    r = CliRunner().invoke(main_group, ["no-such-command"])
    assert r.exit_code == 2 and "No such command" in r.output
