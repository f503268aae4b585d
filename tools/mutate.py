"""Mutation testing of aracmm's core: plant small bugs one at a time and see if the tests notice.

Usage (from the repository root, the venv active; outside the normal CI time budget)::

    python tools/mutate.py --module kinematics --max 40        # a sample of 40 mutants
    python tools/mutate.py --module all --max 25 --json out.json
    python tools/mutate.py --module fitting --list              # the mutation sites, no runs
    python tools/mutate.py --planted                            # issue 22's planted bugs

Each mutant is one change made with Python's ``ast`` at one site of one source file:

- ``cmp``: a comparison flipped at its boundary or negated (``<`` -> ``<=``, ``>=`` -> ``>``,
  ``==`` <-> ``!=``, ``is`` <-> ``is not``, ``in`` <-> ``not in``);
- ``arith``: ``+`` <-> ``-``, ``*`` <-> ``/`` (also in ``+=`` etc.);
- ``const``: an off-by-one number (``n`` -> ``n + 1``);
- ``sign``: a unary minus dropped (``-x`` -> ``x``);
- ``bool``: ``not x`` -> ``x``, ``and`` <-> ``or``, ``True`` <-> ``False``, an ``if``/``while``
  condition negated;
- ``return``: ``return expr`` -> ``return None``.

Docstrings, strings, f-strings, annotations and lines marked ``# pragma: no mutate`` are left
alone. The mutant is written into a private copy of the repository (the working tree is
never touched), and only the module's own test files run against it, with ``-x`` and a
timeout; a mutant is *killed* when they fail (or time out), *survives* when they pass. The
sample is drawn with a fixed seed (``--seed``), so a run is reproducible. Survivors known to be
equivalent (no test could tell them from the original) are listed with their reason in
``tools/equivalent_mutants.txt`` and reported as such. See docs/testing.md.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

#: module name -> (source files, the test files that run against its mutants, with any
#: pytest options)
MODULES: dict[str, tuple[list[str], list[str]]] = {
    "kinematics": (
        [
            "aracmm/kinematics/arm.py",
            "aracmm/kinematics/forward.py",
            "aracmm/kinematics/inverse.py",
        ],
        ["tests/test_kinematics.py"],
    ),
    "fitting": (["aracmm/fitting.py"], ["tests/test_fitting.py", "tests/test_cli_fit.py"]),
    "compare": (
        ["aracmm/geometry.py", "aracmm/compare/index.py"],
        ["tests/test_compare.py"],
    ),
    "protocol": (
        ["aracmm/link/protocol/wire.py", "aracmm/link/protocol/segments.py"],
        ["tests/test_protocol.py"],
    ),
    "scan": (
        ["aracmm/procedures/scan_files.py", "aracmm/procedures/cycle.py"],
        # the sphere-cap scan takes a minute and tests the normals, not the journal or cycle
        ["tests/test_scan.py", "-k", "not sphere_cap"],
    ),
    "motion": (["aracmm/motion/segments.py"], ["tests/test_motion.py"]),
    "calibration": (
        [
            "aracmm/calibration/model.py",
            "aracmm/calibration/identify.py",
            "aracmm/calibration/plan.py",
            "aracmm/calibration/planfile.py",
        ],
        # the fast file first: with -x most mutants fail there in seconds
        ["tests/test_calibration_mutants.py", "tests/test_calibration_math.py"],
    ),
}

EQUIVALENT_FILE = ROOT / "tools" / "equivalent_mutants.txt"

_CMP_SWAP: dict[type[ast.cmpop], type[ast.cmpop]] = {
    ast.Lt: ast.LtE,
    ast.LtE: ast.Lt,
    ast.Gt: ast.GtE,
    ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq,
    ast.Is: ast.IsNot,
    ast.IsNot: ast.Is,
    ast.In: ast.NotIn,
    ast.NotIn: ast.In,
}
_ARITH_SWAP: dict[type[ast.operator], type[ast.operator]] = {
    ast.Add: ast.Sub,
    ast.Sub: ast.Add,
    ast.Mult: ast.Div,
    ast.Div: ast.Mult,
}


@dataclass(frozen=True)
class Mutant:
    """One planted change: ``path`` (relative), the enclosing function, the operator kind,
    where (1-based line, 0-based column span on that line range), the original and mutated
    source of the node."""

    path: str
    func: str
    kind: str
    line: int
    col: int
    end_line: int
    end_col: int
    before: str
    after: str

    @property
    def key(self) -> str:
        """Stable across line shifts: file, function, kind, before -> after (and the
        occurrence number, added by :func:`sites`)."""
        return (
            f"{self.path}::{self.func}::{self.kind}::{_short(self.before)} -> {_short(self.after)}"
        )

    def apply(self, source: str) -> str:
        lines = source.splitlines(keepends=True)
        start = sum(len(x) for x in lines[: self.line - 1]) + _byte_to_char(
            lines[self.line - 1], self.col
        )
        end = sum(len(x) for x in lines[: self.end_line - 1]) + _byte_to_char(
            lines[self.end_line - 1], self.end_col
        )
        return source[:start] + self.after + source[end:]


def _short(text: str, n: int = 70) -> str:
    """One line of at most ``n`` characters."""
    t = " ".join(text.split())
    return t if len(t) <= n else t[: n - 3] + "..."


def _byte_to_char(line: str, col: int) -> int:
    """ast columns are UTF-8 byte offsets."""
    return len(line.encode("utf-8")[:col].decode("utf-8"))


def _docstring_nodes(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                out.add(id(body[0].value))
    return out


def _skipped_nodes(tree: ast.AST) -> set[int]:
    """Nodes never mutated: annotations, f-strings, docstrings (and everything inside)."""
    skip: set[int] = set()

    def mark(n: ast.AST | None) -> None:
        if n is not None:
            for sub in ast.walk(n):
                skip.add(id(sub))

    for node in ast.walk(tree):
        if isinstance(node, ast.AnnAssign):
            mark(node.annotation)
        elif isinstance(node, ast.arg):
            mark(node.annotation)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            mark(node.returns)
        elif isinstance(node, ast.JoinedStr):
            mark(node)
    skip |= _docstring_nodes(tree)
    return skip


def _replacements(node: ast.AST) -> Iterator[tuple[str, ast.AST]]:
    """(kind, mutated copy of ``node``) for every mutation of this very node."""
    import copy

    if isinstance(node, ast.Compare):
        for i, op in enumerate(node.ops):
            new = _CMP_SWAP.get(type(op))
            if new is not None:
                m = copy.deepcopy(node)
                m.ops[i] = new()
                yield "cmp", m
    elif isinstance(node, ast.BinOp):
        new = _ARITH_SWAP.get(type(node.op))
        if new is not None:
            m = copy.deepcopy(node)
            m.op = new()
            yield "arith", m
    elif isinstance(node, ast.AugAssign):
        new = _ARITH_SWAP.get(type(node.op))
        if new is not None:
            m = copy.deepcopy(node)
            m.op = new()
            yield "arith", m
    elif isinstance(node, ast.Constant):
        v = node.value
        if isinstance(v, bool):
            yield "bool", ast.Constant(not v)
        elif isinstance(v, int | float) and not isinstance(v, complex):
            yield "const", ast.Constant(v + 1)
    elif isinstance(node, ast.UnaryOp):
        if isinstance(node.op, ast.USub):
            yield "sign", copy.deepcopy(node.operand)
        elif isinstance(node.op, ast.Not):
            yield "bool", copy.deepcopy(node.operand)
    elif isinstance(node, ast.BoolOp):
        m = copy.deepcopy(node)
        m.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
        yield "bool", m
    elif isinstance(node, ast.Return) and node.value is not None:
        if not (isinstance(node.value, ast.Constant) and node.value.value is None):
            yield "return", ast.Return(ast.Constant(None))


def _negated_tests(node: ast.AST) -> Iterator[tuple[ast.expr, ast.expr]]:
    if isinstance(node, ast.If | ast.While) and not isinstance(node.test, ast.UnaryOp):
        yield node.test, ast.UnaryOp(ast.Not(), node.test)


def sites(path: str) -> list[Mutant]:
    """Every mutant of one source file (relative ``path``), in source order."""
    source = (ROOT / path).read_text(encoding="utf-8")
    tree = ast.parse(source)
    lines = source.splitlines()
    skip = _skipped_nodes(tree)
    out: list[Mutant] = []
    funcs: list[tuple[int, int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            funcs.append((node.lineno, node.end_lineno or node.lineno, node.name))

    def func_of(line: int) -> str:
        best = ("<module>", 10**9)
        for a, b, name in funcs:
            if a <= line <= b and b - a < best[1]:
                best = (name, b - a)
        return best[0]

    def add(kind: str, target: ast.AST, mutated: ast.AST, as_statement: bool) -> None:
        ln, col = target.lineno, target.col_offset  # type: ignore[attr-defined]
        eln, ecol = target.end_lineno, target.end_col_offset  # type: ignore[attr-defined]
        if "pragma: no mutate" in lines[ln - 1]:
            return
        before = ast.get_source_segment(source, target) or ""
        after = ast.unparse(mutated)
        if not as_statement:
            after = f"({after})"
        if after.strip("()") == before.strip("()"):
            return
        out.append(Mutant(path, func_of(ln), kind, ln, col, eln, ecol, before, after))

    for node in ast.walk(tree):
        if id(node) in skip or not hasattr(node, "lineno"):
            continue
        for kind, mutated in _replacements(node):
            stmt = isinstance(node, ast.Return | ast.AugAssign)
            if isinstance(node, ast.Return):
                # keep the statement's own indentation: replace only its value
                add(kind, node.value, ast.Constant(None), False)  # type: ignore[arg-type]
            else:
                add(kind, node, mutated, stmt)
        for test, neg in _negated_tests(node):
            if id(test) not in skip:
                add("bool", test, neg, False)
    out.sort(key=lambda m: (m.line, m.col, m.kind, m.after))
    return out


def keyed(mutants: list[Mutant]) -> list[tuple[str, Mutant]]:
    """Stable keys: :attr:`Mutant.key` plus the occurrence number among equal keys."""
    seen: dict[str, int] = {}
    out = []
    for m in mutants:
        k = m.key
        seen[k] = seen.get(k, 0) + 1
        out.append((f"{k} #{seen[k]}", m))
    return out


def load_equivalent() -> dict[str, str]:
    """``tools/equivalent_mutants.txt``: ``key<TAB>reason`` lines (``#`` comments)."""
    out: dict[str, str] = {}
    if EQUIVALENT_FILE.exists():
        for raw in EQUIVALENT_FILE.read_text(encoding="utf-8").splitlines():
            if not raw.strip() or raw.startswith("#"):
                continue
            key, _, reason = raw.partition("\t")
            out[key.strip()] = reason.strip()
    return out


# -------------------------------------------------------------------------------- running


class Sandbox:
    """A private copy of the repository (package, tests, configs, examples) to mutate."""

    def __init__(self) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="aracmm-mutate-"))
        ignore = shutil.ignore_patterns(
            ".venv", ".git", "__pycache__", ".hypothesis", ".pytest_cache", ".mypy_cache", "build"
        )
        for name in ("aracmm", "tests", "configs", "examples", "benchmarks", "docs", "firmware"):
            src = ROOT / name
            if src.exists():
                shutil.copytree(src, self.dir / name, symlinks=True, ignore=ignore)
        for name in ("pyproject.toml", "README.md"):
            if (ROOT / name).exists():
                shutil.copy2(ROOT / name, self.dir / name)

    def run(self, tests: list[str], timeout: float) -> tuple[str, float, str]:
        """Run ``tests`` in the copy: ("passed" | "failed" | "timeout" | "error", seconds,
        the last lines of output)."""
        env = dict(os.environ)
        env["PYTHONPATH"] = str(self.dir) + os.pathsep + env.get("PYTHONPATH", "")
        env.setdefault("ARACMM_THREADS", "1")
        cmd = [
            sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:randomly",
            "-p", "no:cacheprovider", "--no-header", "-o", "addopts=", *tests,
        ]  # fmt: skip
        t0 = time.monotonic()
        try:
            r = subprocess.run(
                cmd, cwd=self.dir, env=env, capture_output=True, text=True, timeout=timeout
            )
        except subprocess.TimeoutExpired:
            return "timeout", time.monotonic() - t0, ""
        dt = time.monotonic() - t0
        tail = "\n".join((r.stdout + r.stderr).strip().splitlines()[-3:])
        if r.returncode == 0:
            return "passed", dt, tail
        if r.returncode == 1:
            return "failed", dt, tail
        return "error", dt, tail

    def write(self, path: str, text: str) -> None:
        (self.dir / path).write_text(text, encoding="utf-8")
        # a stale bytecode file of the same size and mtime could be taken for the new source
        for pyc in (self.dir / path).parent.glob(f"__pycache__/{Path(path).stem}.*.pyc"):
            pyc.unlink()

    def close(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


@dataclass
class Outcome:
    key: str
    path: str
    line: int
    kind: str
    before: str
    after: str
    result: str  # killed | survived | timeout | equivalent-survived | invalid
    seconds: float
    note: str = ""


def run_module(
    name: str,
    max_n: int | None,
    seed: int,
    timeout: float | None,
    verbose: bool,
    only: list[str] | None = None,
) -> dict[str, object]:
    files, tests = MODULES[name]
    # test files not written yet are left out; options and their values are kept
    tests = [t for t in tests if not t.startswith("tests/") or (ROOT / t.split("::")[0]).exists()]
    all_sites: list[tuple[str, Mutant]] = []
    for f in files:
        all_sites += keyed(sites(f))
    rng = random.Random(f"{seed}:{name}")
    sample = list(all_sites)
    rng.shuffle(sample)
    if only:
        sample = [(k, m) for k, m in sample if any(o in k for o in only)]
    if max_n is not None:
        sample = sample[:max_n]
    equivalent = load_equivalent()
    box = Sandbox()
    try:
        status, base_s, tail = box.run(tests, timeout=3600)
        if status != "passed":
            raise SystemExit(f"mutate: {name}: the tests fail without a mutant:\n{tail}")
        limit = timeout if timeout is not None else max(30.0, 3.0 * base_s + 10.0)
        print(
            f"{name}: {len(all_sites)} sites, running {len(sample)} mutants "
            f"(tests {base_s:.1f} s unmutated, timeout {limit:.0f} s)",
            flush=True,
        )
        originals = {f: (ROOT / f).read_text(encoding="utf-8") for f in files}
        outcomes: list[Outcome] = []
        for k, (key, m) in enumerate(sample, 1):
            text = m.apply(originals[m.path])
            try:
                compile(text, m.path, "exec")
            except SyntaxError as exc:
                outcomes.append(
                    Outcome(
                        key, m.path, m.line, m.kind, m.before, m.after, "invalid", 0.0, str(exc)
                    )
                )
                continue
            box.write(m.path, text)
            try:
                status, dt, tail = box.run(tests, timeout=limit)
            finally:
                box.write(m.path, originals[m.path])
            if status in ("failed", "error"):
                result = "killed"
            elif status == "timeout":
                result = "timeout"
            else:
                result = "equivalent-survived" if key in equivalent else "survived"
            note = equivalent.get(key, "") if result == "equivalent-survived" else ""
            outcomes.append(
                Outcome(key, m.path, m.line, m.kind, m.before, m.after, result, dt, note)
            )
            if verbose or result == "survived":
                print(
                    f"  [{k}/{len(sample)}] {result:9s} {m.path}:{m.line} {m.kind}: "
                    f"{m.before} -> {m.after}",
                    flush=True,
                )
    finally:
        box.close()
    valid = [o for o in outcomes if o.result != "invalid"]
    killed = sum(o.result in ("killed", "timeout") for o in valid)
    equiv = sum(o.result == "equivalent-survived" for o in valid)
    survived = [o for o in valid if o.result == "survived"]
    denom = len(valid) - equiv
    return {
        "module": name,
        "sites": len(all_sites),
        "sampled": len(valid),
        "killed": killed,
        "timeouts": sum(o.result == "timeout" for o in valid),
        "equivalent": equiv,
        "survived": len(survived),
        "killed_share": killed / len(valid) if valid else None,
        "killed_share_of_non_equivalent": killed / denom if denom else None,
        "seed": seed,
        "outcomes": [asdict(o) for o in outcomes],
    }


# -------------------------------------------------------------------------------- planted bugs

#: issue 22's table: (where, file, original text, planted text, test files expected to catch it)
PLANTED: list[tuple[str, str, str, str, list[str]]] = [
    (
        "kinematics _solve_chunk: sign flip in the singular wrist's theta6",
        "aracmm/kinematics/inverse.py",
        "th6[idx] = np.arctan2(c4 * a21 - s4 * a11,",
        "th6[idx] = np.arctan2(-(c4 * a21 - s4 * a11),",
        ["tests/test_kinematics.py"],
    ),
    (
        "fitting _covariance: divide by n instead of n - k",
        "aracmm/fitting.py",
        "return inv * (float(residuals @ residuals) / (n - k))",
        "return inv * (float(residuals @ residuals) / n)",
        ["tests/test_fitting.py", "tests/test_cli_fit.py"],
    ),
    (
        "scan Journal.latest: the first record of a point wins",
        "aracmm/procedures/scan_files.py",
        "            out[(r.i, r.k)] = r\n",
        "            out.setdefault((r.i, r.k), r)\n",
        ["tests/test_scan.py", "-k", "not sphere_cap"],
    ),
    (
        "scan measure_point: the spread check always passes",
        "aracmm/procedures/cycle.py",
        "if spread <= cycle.spread_tol:",
        "if True:",
        ["tests/test_scan.py", "-k", "not sphere_cap"],
    ),
    (
        "protocol Decoder.feed: LEN check > becomes >=",
        "aracmm/link/protocol/wire.py",
        "if b > max_payload:",
        "if b >= max_payload:",
        ["tests/test_protocol.py"],
    ),
    (
        "kinematics ik_one: J6 limit check off",
        "aracmm/kinematics/inverse.py",
        "lims.append(all(qmin[j] <= q[j] <= qmax[j] for j in range(6)))",
        "lims.append(all(qmin[j] <= q[j] <= qmax[j] for j in range(5)))",
        ["tests/test_kinematics.py"],
    ),
    (
        "protocol escape: STOP not escaped",
        "aracmm/link/protocol/wire.py",
        '        .replace(b"\\x18", b"\\x7d\\x38")\n',
        "",
        ["tests/test_protocol.py"],
    ),
]


def run_planted(timeout: float) -> list[dict[str, object]]:
    box = Sandbox()
    out = []
    try:
        for where, path, old, new, tests in PLANTED:
            src = (ROOT / path).read_text(encoding="utf-8")
            if src.count(old) != 1:
                out.append({"bug": where, "result": "not planted: the original text moved"})
                print(f"  ?? {where}: the original text is not found once in {path}")
                continue
            box.write(path, src.replace(old, new))
            try:
                status, dt, tail = box.run(tests, timeout=timeout)
            finally:
                box.write(path, src)
            caught = status != "passed"
            out.append({"bug": where, "caught": caught, "seconds": round(dt, 1), "tail": tail})
            print(f"  {'caught' if caught else 'MISSED'}  {where} ({dt:.0f} s)", flush=True)
    finally:
        box.close()
    return out


# -------------------------------------------------------------------------------- main


def _exit_on_sigterm(signum: int, frame: object) -> None:
    raise SystemExit(f"mutate: stopped by signal {signum}")  # the sandbox is removed on the way


def main(argv: list[str] | None = None) -> int:
    import signal

    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--module", default="all", help=f"one of {', '.join(MODULES)}, or all")
    ap.add_argument("--max", type=int, default=None, help="sample size per module (default all)")
    ap.add_argument("--seed", type=int, default=22, help="seed of the sample")
    ap.add_argument("--timeout", type=float, default=None, help="seconds per mutant")
    ap.add_argument("--list", action="store_true", help="list the mutation sites, run nothing")
    ap.add_argument(
        "--only",
        action="append",
        default=None,
        help="run only the mutants whose key contains this text (repeatable; keys: --list)",
    )
    ap.add_argument("--planted", action="store_true", help="run issue 22's planted bugs")
    ap.add_argument("--json", default=None, help="write the full report here")
    ap.add_argument("-v", "--verbose", action="store_true", help="print every mutant's result")
    a = ap.parse_args(argv)
    if a.planted:
        res = run_planted(a.timeout or 900.0)
        if a.json:
            Path(a.json).write_text(json.dumps(res, indent=2) + "\n")
        return 0 if all(r.get("caught") for r in res) else 1
    names = list(MODULES) if a.module == "all" else [a.module]
    for n in names:
        if n not in MODULES:
            ap.error(f"unknown module {n!r}; choose from {', '.join(MODULES)} or all")
    if a.list:
        for n in names:
            for key, m in keyed([s for f in MODULES[n][0] for s in sites(f)]):
                print(f"{m.path}:{m.line}\t{key}")
        return 0
    reports = []
    for n in names:
        r = run_module(n, a.max, a.seed, a.timeout, a.verbose, a.only)
        reports.append(r)
        share = r["killed_share_of_non_equivalent"]
        print(
            f"{n}: {r['killed']}/{r['sampled']} killed"
            f" ({r['equivalent']} equivalent, {r['survived']} survived)"
            + (f": {100 * share:.0f} % of the non-equivalent" if share is not None else ""),
            flush=True,
        )
        for o in r["outcomes"]:  # type: ignore[attr-defined]
            if o["result"] == "survived":
                print(f"    survivor  {o['key']}  ({o['path']}:{o['line']})")
    if a.json:
        Path(a.json).write_text(json.dumps(reports, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
