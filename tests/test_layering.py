"""The house's rules, checked from the source (nothing is imported): which rooms may import
which (docs/architecture.md), module sizes, and no numerical work in the CLI."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "aracmm"

#: Pure math and file formats: no I/O rooms (link, simulator, procedures, CLI) and no serial.
PURE = (
    "aracmm.kinematics",
    "aracmm.transforms",
    "aracmm.geometry",
    "aracmm.fitting",
    "aracmm.shapes",
    "aracmm.surface",
    "aracmm.io",
    "aracmm.link.protocol",
    "aracmm.motion",
    "aracmm.planning",
    "aracmm.metrology",
    "aracmm.trigger",
    "aracmm.compare",
    "aracmm.calibration",
    "aracmm.inspection",
)
IO_ROOMS = ("aracmm.link", "aracmm.sim", "aracmm.procedures", "aracmm.cli", "serial")
#: ... except the protocol codec, which is pure itself (motion takes its wire limits from it).
CODEC = "aracmm.link.protocol"

MAX_LINES = 800
MAX_CLI_LINES = 400


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _imports(path: Path, name: str) -> set[str]:
    """Every module a file imports, at the top or inside a function (lazy imports count)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the package
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            found.add(mod)
            found.update(f"{mod}.{a.name}" for a in node.names)
    return found


def _within(mod: str, room: str) -> bool:
    return mod == room or mod.startswith(room + ".")


def _violations(rules: list[tuple[str, tuple[str, ...], str]]) -> list[str]:
    mods = _modules()
    out = []
    for name, path in mods.items():
        imports = _imports(path, name)
        for room, forbidden, why in rules:
            if not _within(name, room):
                continue
            for imp in sorted(imports):
                if (
                    any(_within(imp, f) for f in forbidden)
                    and not _within(imp, room)
                    and not (forbidden is IO_ROOMS and _within(imp, CODEC))
                ):
                    out.append(f"{name} imports {imp}: {why}")
    return out


def test_pure_modules_import_no_io_rooms() -> None:
    rules = [(room, IO_ROOMS, "pure math and formats know no I/O") for room in PURE]
    assert _violations(rules) == []


def test_link_knows_nothing_of_the_simulator() -> None:
    assert _violations([("aracmm.link", ("aracmm.sim",), "the link is hardware-neutral")]) == []


def test_procedures_use_the_machine_contract_not_the_link() -> None:
    rules = [("aracmm.procedures", ("aracmm.link", "aracmm.sim", "aracmm.cli"), "use machine")]
    assert _violations(rules) == []


def test_only_the_cli_imports_the_cli() -> None:
    mods = _modules()
    bad = [
        f"{name} imports {imp}"
        for name, path in mods.items()
        if not _within(name, "aracmm.cli") and name != "aracmm.__main__"
        for imp in _imports(path, name)
        if _within(imp, "aracmm.cli")
    ]
    assert bad == []


def test_module_sizes() -> None:
    too_long = []
    for name, path in _modules().items():
        n = len(path.read_text(encoding="utf-8").splitlines())
        limit = MAX_CLI_LINES if _within(name, "aracmm.cli") else MAX_LINES
        if n > limit:
            too_long.append(f"{name}: {n} lines (limit {limit})")
    assert too_long == []


def test_no_numerical_work_in_the_cli() -> None:
    bad = []
    for name, path in _modules().items():
        if not _within(name, "aracmm.cli"):
            continue
        text = path.read_text(encoding="utf-8")
        bad += [f"{name}: {w}" for w in ("linalg", "scipy") if w in text]
    assert bad == []


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("from aracmm.sim.port import register\n", "aracmm.link.x imports aracmm.sim"),
        ("def f():\n    import aracmm.sim.board\n", "aracmm.link.x imports aracmm.sim"),
        ("from ..sim import port\n", "aracmm.link.x imports aracmm.sim"),
    ],
)
def test_the_checker_sees_violations(tmp_path: Path, source: str, expected: str) -> None:
    """The rules above could not fail if the import reader missed an import form."""
    f = tmp_path / "x.py"
    f.write_text(source)
    imports = _imports(f, "aracmm.link.x")
    assert any(_within(i, "aracmm.sim") for i in imports), (expected, imports)
