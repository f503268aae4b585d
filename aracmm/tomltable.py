"""Validating TOML tables key by key (the arm model, worlds, plans): :class:`TomlTable` takes
keys one at a time with their types and ranges and refuses what is left, each problem one
:class:`~aracmm.errors.ConfigError` line naming the file and the key."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from aracmm.errors import ConfigError


class TomlTable:
    """A TOML table being validated: takes keys one by one, then refuses what is left."""

    def __init__(
        self, data: dict[str, Any], path: str, where: str, doc: str = "configs/ar3.toml"
    ) -> None:
        self.data = dict(data)
        self.path = path
        self.where = where
        #: where the known keys are documented (named when a key is unknown)
        self.doc = doc

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def fail(self, name: str, problem: str) -> ConfigError:
        return ConfigError(f"{self.path}: {self.key(name)}: {problem}")

    def _raw(self, name: str, default: Any) -> Any:
        if name not in self.data:
            if default is _REQUIRED:
                raise self.fail(name, "missing (required)")
            return default
        return self.data.pop(name)

    def number(
        self,
        name: str,
        lo: float = -math.inf,
        hi: float = math.inf,
        *,
        lo_open: bool = False,
        default: Any = None,
        least: float | None = None,
    ) -> float:
        v = self._raw(name, _REQUIRED if default is None else default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.fail(name, f"must be a number, got {type(v).__name__} {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise self.fail(name, f"must be finite, got {v}")
        if v < lo or v > hi or (lo_open and v == lo):
            low = f"> {lo:g}" if lo_open else f">= {lo:g}"
            raise self.fail(name, f"must be {low} and <= {hi:g}, got {v:g}")
        if least is not None and v < least:  # e.g. 1e-300: positive, but no arm's value
            raise self.fail(name, f"must be at least {least:g}, got {v:g}")
        return v

    def integer(self, name: str, lo: int, hi: int) -> int:
        v = self._raw(name, _REQUIRED)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(name, f"must be an integer, got {type(v).__name__} {v!r}")
        if v < lo or v > hi:
            raise self.fail(name, f"must be between {lo} and {hi}, got {v}")
        return v

    def boolean(self, name: str, default: bool) -> bool:
        v = self._raw(name, default)
        if not isinstance(v, bool):
            raise self.fail(name, f"must be true or false, got {v!r}")
        return v

    def string(self, name: str, choices: tuple[str, ...] | None = None) -> str:
        v = self._raw(name, _REQUIRED)
        if not isinstance(v, str) or not v:
            raise self.fail(name, f"must be a non-empty string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.fail(name, f"must be one of {', '.join(choices)}, got {v!r}")
        return v

    def vector3(self, name: str, bound: float, default: tuple[float, float, float]) -> tuple:
        v = self._raw(name, default)
        if (
            not isinstance(v, list | tuple)
            or len(v) != 3
            or any(isinstance(x, bool) or not isinstance(x, int | float) for x in v)
        ):
            raise self.fail(name, f"must be a list of 3 numbers, got {v!r}")
        if any(not math.isfinite(x) or abs(x) > bound for x in v):
            raise self.fail(name, f"each component must be finite and within +-{bound:g}")
        return tuple(float(x) for x in v)

    def points3(self, name: str, least: int, bound: float, *, required: bool = True) -> np.ndarray:
        """A list of ``[x, y, z]`` points (numbers, mm) as ``(n, 3)``, at least ``least``,
        each coordinate finite and within ``+-bound``; absent and not ``required``: none."""
        if name not in self.data:
            if required:
                raise self.fail(name, "missing (required)")
            return np.zeros((0, 3))
        v = self.data.pop(name)
        ok = isinstance(v, list) and all(
            isinstance(p, list)
            and len(p) == 3
            and all(not isinstance(x, bool) and isinstance(x, int | float) for x in p)
            for p in v
        )
        if not ok:
            raise self.fail(name, "must be a list of [x, y, z] points (numbers, mm)")
        a = np.array(v, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(a).all() or (np.abs(a) > bound).any():
            raise self.fail(name, f"every coordinate must be finite and within +-{bound:g} mm")
        if len(a) < least:
            raise self.fail(name, f"needs at least {least} points, got {len(a)}")
        return a

    def subtable(self, name: str) -> dict[str, Any]:
        v = self._raw(name, _REQUIRED)
        if not isinstance(v, dict):
            raise self.fail(name, f"must be a table, got {type(v).__name__}")
        return v

    def finish(self) -> None:
        if self.data:
            name = sorted(self.data)[0]
            raise self.fail(name, f"unknown key (check the spelling; see {self.doc})")


_REQUIRED = object()
