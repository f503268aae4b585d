"""Shared pieces of the command line: the group, error handling, parameter types, output
helpers."""

from __future__ import annotations

import errno
import importlib
import json
import math
import os
import sys
from typing import Any

import click

from aracmm import __version__
from aracmm.errors import AracmmError
from aracmm.signals import interrupts_as_keyboard

#: Accept negative numbers as positional arguments (``aracmm fk 0 -90 1.05 0 0 0``).
NUMBERS = {"ignore_unknown_options": True}

#: The largest magnitude a number on the command line may have (mm, deg, mm/s, ...): a
#: kilometre is far beyond any arm; bigger values are typing errors.
MAX_MAGNITUDE = 1e6


class FiniteFloat(click.ParamType):
    """A float that is finite and at most :data:`MAX_MAGNITUDE` in size (no nan, inf, 1e300)."""

    name = "number"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if isinstance(value, float | int) and not isinstance(value, bool):
            v = float(value)
        else:
            try:
                v = float(str(value).strip())
            except ValueError:
                self.fail(f"{value!r} is not a valid float", param, ctx)
        if not math.isfinite(v):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        if abs(v) > MAX_MAGNITUDE:
            self.fail(f"{value!r} is too large (at most {MAX_MAGNITUDE:g} in size)", param, ctx)
        return v


#: Use as ``type=FINITE`` for every float option and argument.
FINITE = FiniteFloat()


def os_error_message(exc: OSError) -> str:
    """One line for an OS error: the file, what went wrong (``No space left on device``)."""
    what = exc.strerror or str(exc) or type(exc).__name__
    if exc.errno == errno.ENAMETOOLONG:
        what = "file name too long"
    name = exc.filename
    if name is not None:
        shown = os.fsdecode(name) if isinstance(name, bytes | os.PathLike) else str(name)
        return f"{shown}: {what}"
    return what


#: Options that take a position ``X Y Z`` and accept a taught point ``@NAME`` instead.
POINT_OPTIONS = ("--corner", "--center", "--at", "--to")


def expand_taught_points(args: list[str]) -> list[str]:
    """``args`` with every ``@NAME`` right after one of :data:`POINT_OPTIONS` (also
    ``--corner=@NAME``) replaced by the three numbers of the point taught as NAME in the points
    file (``$ARACMM_POINTS``, else ``./aracmm-points.toml``: :mod:`aracmm.procedures.points`);
    nothing after ``--`` is touched."""
    if not any(a.startswith("@") or "=@" in a for a in args):
        return args
    from aracmm.procedures.points import resolve_point

    out: list[str] = []
    for i, a in enumerate(args):
        if a == "--":
            out += args[i:]
            break
        prev = args[i - 1] if i else ""
        opt, eq, value = a.partition("=")
        if a.startswith("@") and prev in POINT_OPTIONS:
            out += [repr(v) for v in resolve_point(a[1:])]
        elif eq and opt in POINT_OPTIONS and value.startswith("@"):
            out += [opt, *(repr(v) for v in resolve_point(value[1:]))]
        else:
            out.append(a)
    return out


class AracmmGroup(click.Group):
    """Every failure a user can cause as ``aracmm: <message>`` on stderr and exit code 2:
    :class:`AracmmError`, click's usage errors, OS errors (a full disk, a read-only folder),
    running out of memory; Ctrl-C, SIGTERM and SIGHUP end a command as an interrupt.

    Commands may be registered lazily (:attr:`lazy`): a command's module is imported when the
    command is looked up (to run it, or for its own ``--help``), not at start-up, so that
    ``aracmm fk`` does not pay for the comparison code and its libraries. The group's
    ``--help`` lists a lazy command from its table entry, importing nothing.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        #: name -> (the module that registers the command, the first paragraph of its help)
        self.lazy: dict[str, tuple[str, str]] = {}

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*self.commands, *self.lazy})

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in self.commands and cmd_name in self.lazy:
            importlib.import_module(self.lazy[cmd_name][0])  # registers it on this group
        return super().get_command(ctx, cmd_name)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """click's listing, with a command not yet imported shown from its table entry."""
        listed: list[tuple[str, click.Command]] = []
        for name in self.list_commands(ctx):
            cmd = self.commands.get(name)
            if cmd is None:
                cmd = click.Command(name, help=self.lazy[name][1])
            if not cmd.hidden:
                listed.append((name, cmd))
        if listed:
            limit = formatter.width - 6 - max(len(name) for name, _ in listed)
            with formatter.section("Commands"):
                formatter.write_dl([(name, c.get_short_help_str(limit)) for name, c in listed])

    def main(
        self,
        args: Any = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        **kwargs: Any,
    ) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, False, **kwargs)
        code = 0
        try:
            args = expand_taught_points(list(sys.argv[1:] if args is None else args))
        except AracmmError as exc:
            click.echo(f"aracmm: {exc}", err=True)
            sys.exit(2)
        try:
            with interrupts_as_keyboard():
                rv = super().main(args, prog_name, complete_var, False, **kwargs)
            code = rv if isinstance(rv, int) and not isinstance(rv, bool) else 0
        except click.UsageError as exc:
            ctx = exc.ctx
            hint = f" (see {ctx.command_path} --help)" if ctx is not None else ""
            click.echo(f"aracmm: {exc.format_message()}{hint}", err=True)
            code = 2
        except click.ClickException as exc:
            click.echo(f"aracmm: {exc.format_message()}", err=True)
            code = exc.exit_code
        except (click.Abort, KeyboardInterrupt, EOFError):
            click.echo("aracmm: interrupted", err=True)
            code = 2
        sys.exit(code)

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except AracmmError as exc:
            click.echo(f"aracmm: {exc}", err=True)
            sys.exit(2)
        except BrokenPipeError:  # e.g. `aracmm ... | head`
            sys.exit(0)
        except OSError as exc:
            click.echo(f"aracmm: {os_error_message(exc)}", err=True)
            sys.exit(2)
        except MemoryError:
            click.echo("aracmm: out of memory: the request is too large", err=True)
            sys.exit(2)


@click.group(cls=AracmmGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="aracmm")
def main_group() -> None:
    """aracmm: an AR3-style robot arm and a touch probe as a coordinate measuring machine.

    Every command has --help with an example. Lengths are in mm and angles in degrees.
    """


def usage_error(message: str) -> AracmmError:
    """A bad-argument error (one line, exit code 2)."""
    return AracmmError(message)


def to_jsonable(value: Any) -> Any:
    """numpy arrays and scalars as plain lists, bools, ints, floats; a non-finite float as None."""
    np = sys.modules.get("numpy")  # not imported: no value can be a numpy one (start-up time)
    if isinstance(value, dict):
        return {k: to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if np is not None and isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if np is not None and isinstance(value, np.bool_):
        return bool(value)
    if np is not None and isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float) or (np is not None and isinstance(value, np.floating)):
        f = float(value)
        if not math.isfinite(f):
            return None
        return f
    return value


def echo_json(value: Any) -> None:
    click.echo(json.dumps(to_jsonable(value), indent=2))
