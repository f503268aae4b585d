"""Shared pieces of the command line: the group, error handling, output helpers."""

from __future__ import annotations

import json
import math
import sys
from typing import Any

import click
import numpy as np

from aracmm import __version__
from aracmm.errors import AracmmError

#: Accept negative numbers as positional arguments (``aracmm fk 0 -90 1.05 0 0 0``).
NUMBERS = {"ignore_unknown_options": True}


class AracmmGroup(click.Group):
    """Turns :class:`AracmmError` into ``aracmm: <message>`` on stderr and exit code 2."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except AracmmError as exc:
            click.echo(f"aracmm: {exc}", err=True)
            sys.exit(2)
        except BrokenPipeError:  # e.g. `aracmm ... | head`
            sys.exit(0)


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
    """numpy arrays and scalars to plain lists and floats, rounding away float noise."""
    if isinstance(value, dict):
        return {k: to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        f = float(value)
        if not math.isfinite(f):
            return None
        return f
    return value


def echo_json(value: Any) -> None:
    click.echo(json.dumps(to_jsonable(value), indent=2))
