"""Executable documentation: extract the commands of the markdown files and the ``--help``
examples, run them in order in a scratch folder on the simulator, check what the text says.

Used by ``tests/test_docs_commands.py``; also a script, for a writer checking one document::

    python tests/doc_commands.py docs/compare.md          # run it, print each failure
    python tests/doc_commands.py --help-examples

What is extracted:

- fenced blocks tagged ``sh``, ``bash``, ``shell`` or ``console`` (commands: one logical line
  each, ``\\`` continues a line; in ``console`` blocks only the lines after a ``$`` prompt) and
  ``python`` blocks (each run as a script);
- the ``Example:`` / ``Examples:`` paragraph of every command's help text (``aracmm ...`` lines;
  a trailing ``\\`` continues one).

Markers, HTML comments (invisible on GitHub), written right before a block:

- ``<!-- doc-test: hardware -->``, ``slow``, ``manual`` (interactive, a background server, a
  second terminal), ``ci`` (run by ``.ci/run`` itself), ``fragment`` (a snippet meant for a
  larger program), each optionally followed by ``, free text``: the block is only checked, not
  run: shell syntax (``bash -n``), every ``aracmm`` command's arguments parsed by the real
  command line without invoking it, every ``python SCRIPT.py --opt`` against the script's
  ``--help``, Python blocks compiled.

And right after a block:

- ``<!-- doc-test: expect N KEY=VALUE ... -->``: the N-th command of the block above (from 1,
  not counting shell assignments such as ``G="..."``) printed JSON in which KEY (dotted, list
  indices as numbers: ``exact.chamfer``, ``points.0.x``) equals VALUE to the precision VALUE
  is written with (``0.192``: within 0.0005), or within an explicit ``VALUE~TOL``;
  ``exit=N`` expects that exit code, ``file=NAME`` that the file exists afterwards.

A comment on a command (or the comment lines right above it) that says ``writes`` followed by
file names (``wing.stl, wing.ply``) makes those files expected after the command.

``ARACMM_DOCTEST_SLOW=1`` (``make doctest-slow``) runs the ``slow`` blocks too, with their
figures.

Documents owned by someone who has not opted in (:data:`OPT_IN`) are checked only, until they
carry ``<!-- doc-test: run -->``.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOCUMENTS = ("README.md", "examples/README.md", *sorted(
    str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")
))  # fmt: skip
#: Documents whose commands are only checked until the file has ``<!-- doc-test: run -->``.
OPT_IN = frozenset({"docs/calibration.md", "docs/simulator.md"})
CHECK_ONLY = frozenset({"hardware", "slow", "manual", "ci", "fragment"})
SHELL_LANGS = frozenset({"sh", "bash", "shell", "console"})
#: What the scratch folder holds: copies (never links) of what a clone's commands read.
SCRATCH_COPIES = ("examples", "configs", "tests/data")
#: Help examples that are only checked (the owner's file cannot carry a marker), and why.
HELP_CHECK_ONLY = {
    "calibrate": "slow (about 40 s of wall time); docs/calibration.md shows it",
    "asme-test volumetric": "slow (20 positions, about 40 s of wall time)",
    "firmware flash": "hardware (a Mega on /dev/ttyACM0)",
    "home": "hardware (a Mega on /dev/ttyACM0)",
    "status": "hardware (a Mega on /dev/ttyACM0)",
    "sim": "manual (serves until interrupted)",
    "teach": "hardware (a homed board that stays homed between commands: a pty or a Mega)",
}
#: The order the help examples run in (files made by one are read by another); then the rest.
HELP_FIRST = ("config show", "config check", "scan")
MARKER = re.compile(r"<!--\s*doc-test:\s*(.*?)\s*-->", re.S)
FILE_NAME = re.compile(r"[\w$./-]*\w\.(?:stl|ply|csv|xyz|json|jsonl|toml|png|md)\b")


@dataclass
class Expect:
    command: int  # 1-based, in its block
    checks: dict[str, str]
    line: int


@dataclass
class Command:
    text: str
    line: int
    files: list[str] = field(default_factory=list)


@dataclass
class Block:
    source: str  # document path or "aracmm CMD --help"
    line: int
    lang: str  # "sh" or "python"
    text: str
    mode: str = "run"  # or the check-only reason
    expects: list[Expect] = field(default_factory=list)

    @property
    def runs(self) -> bool:
        return self.mode == "run"

    def commands(self) -> list[Command]:
        return shell_commands(self.text, self.line, console=self.lang == "console")


# ------------------------------------------------------------------------------- extraction


def parse_markdown(text: str, source: str, run_all: bool = True) -> list[Block]:
    """The runnable blocks of a markdown text, with their markers."""
    blocks: list[Block] = []
    pending: str | None = None  # a check-only marker waiting for its block
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        ln = lines[i]
        m = MARKER.search(ln)
        if m and not ln.lstrip().startswith("```"):
            words = m.group(1)
            kind = words.split(",")[0].split()[0] if words.split() else ""
            if kind == "expect":
                if not blocks:
                    raise ValueError(f"{source}:{i + 1}: an expect marker before any block")
                parts = words.split()
                blocks[-1].expects.append(Expect(int(parts[1]), _pairs(parts[2:]), i + 1))
            elif kind == "slow" and os.environ.get("ARACMM_DOCTEST_SLOW") == "1":
                pass  # the slow tier (make doctest-slow) runs them, figures and all
            elif kind in CHECK_ONLY:
                pending = words
            elif kind != "run":
                raise ValueError(f"{source}:{i + 1}: unknown doc-test marker {words!r}")
            i += 1
            continue
        fence = re.match(r"\s*```+\s*([\w-]*)", ln)
        if fence:
            lang = fence.group(1).lower()
            start = i + 1
            j = start
            while j < len(lines) and not lines[j].strip().startswith("```"):
                j += 1
            body = "\n".join(lines[start:j])
            if lang in SHELL_LANGS or lang == "python":
                mode = pending or ("run" if run_all else "opt-in document, not marked to run")
                kind = lang if lang in ("python", "console") else "sh"
                blocks.append(Block(source, start + 1, kind, body, mode))
            elif pending:
                raise ValueError(f"{source}:{i + 1}: a doc-test marker before a ```{lang} block")
            pending = None
            i = j + 1
            continue
        if ln.strip() and pending:
            raise ValueError(f"{source}:{i + 1}: text between a doc-test marker and its block")
        i += 1
    return blocks


def _pairs(words: Iterable[str]) -> dict[str, str]:
    out = {}
    for w in words:
        k, _, v = w.partition("=")
        out[k] = v
    return out


def document_blocks(rel: str) -> list[Block]:
    text = (ROOT / rel).read_text(encoding="utf-8")
    run_all = rel not in OPT_IN or bool(re.search(r"<!--\s*doc-test:\s*run\s*-->", text))
    return parse_markdown(text, rel, run_all)


def unmarked_command_lines(text: str) -> list[int]:
    """Lines that look like commands inside blocks that are neither run nor declared ``text``."""
    bad, lang, inside = [], "", False
    for n, ln in enumerate(text.splitlines(), 1):
        fence = re.match(r"\s*```+\s*([\w-]*)", ln)
        if fence:
            inside, lang = (not inside), fence.group(1).lower()
            continue
        if inside and lang == "" and re.match(r"\s*(\$ )?(aracmm|python3?) ", ln):
            bad.append(n)
    return bad


def shell_commands(text: str, first_line: int, console: bool = False) -> list[Command]:
    """Logical command lines of a shell block, with the files their comments say they write."""
    out: list[Command] = []
    comments: list[str] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        n = i
        ln = lines[i]
        i += 1
        if console:
            if not ln.startswith("$ "):
                continue
            ln = ln[2:]
        stripped = ln.strip()
        if not stripped:
            comments = []
            continue
        if stripped.startswith("#"):
            comments.append(stripped)
            continue
        while ln.rstrip().endswith("\\") and i < len(lines):
            ln = ln.rstrip()[:-1] + " " + lines[i].strip()
            i += 1
        code, comment = split_comment(ln)
        said = " ".join([*comments, comment])
        files = []
        if "writes" in said:
            files = FILE_NAME.findall(said.split("writes", 1)[1])
        out.append(Command(code.strip(), first_line + n, files))
        comments = []
    return out


def split_comment(line: str) -> tuple[str, str]:
    """``cmd  # comment`` -> (cmd, comment), minding quotes."""
    quote = ""
    for k, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (k == 0 or line[k - 1].isspace()):
            return line[:k], line[k + 1 :].strip()
    return line, ""


def help_examples() -> list[Block]:
    """One block per example line of the commands' help texts, in :data:`HELP_FIRST` order,
    then the command tree's."""
    import click

    from aracmm.cli import main_group

    found: dict[str, list[Block]] = {}

    def walk(cmd: click.Command, path: list[str]) -> None:
        if isinstance(cmd, click.Group):
            for name in cmd.list_commands(click.Context(cmd)):
                sub = cmd.get_command(click.Context(cmd), name)
                if sub is not None:
                    walk(sub, [*path, name])
            return
        name = " ".join(path)
        found[name] = []
        for line in example_lines(cmd.help or ""):
            mode = HELP_CHECK_ONLY.get(name, "run")
            if mode == "run" and "/dev/tty" in line:
                mode = "hardware (a device port)"
            found[name].append(Block(f"aracmm {name} --help", 1, "sh", line, mode))

    walk(main_group, [])
    order = [*[n for n in HELP_FIRST if n in found], *[n for n in found if n not in HELP_FIRST]]
    return [b for n in order for b in found[n]]


def commands_without_example() -> list[str]:
    """Commands whose help text has no Example(s) paragraph."""
    import click

    from aracmm.cli import main_group

    missing: list[str] = []

    def walk(cmd: click.Command, path: list[str]) -> None:
        if isinstance(cmd, click.Group):
            for name in cmd.list_commands(click.Context(cmd)):
                sub = cmd.get_command(click.Context(cmd), name)
                if sub is not None:
                    walk(sub, [*path, name])
        elif not example_lines(cmd.help or ""):
            missing.append(" ".join(path))

    walk(main_group, [])
    return missing


def example_lines(help_text: str) -> list[str]:
    """The ``aracmm ...`` commands of a help text's Example(s) paragraph."""
    paras = re.split(r"\n\s*\n", help_text)
    for p in paras:
        body = p.replace("\b\n", "").strip()
        m = re.match(r"Examples?\b[^:]*:\s*(.*)", body, re.S)
        if not m:
            continue
        out: list[str] = []
        for ln in m.group(1).splitlines():
            s = ln.strip()
            if out and out[-1].endswith("\\"):
                out[-1] = out[-1][:-1].rstrip() + " " + s
            elif s.startswith("aracmm "):
                out.append(s)
            elif s and out:
                out[-1] += " " + s  # a wrapped line of the same command
        return out
    return []


# ---------------------------------------------------------------------------------- running


@dataclass
class Failure:
    where: str
    what: str

    def __str__(self) -> str:
        return f"{self.where}: {self.what}"


def make_scratch(folder: Path) -> Path:
    """A scratch folder with copies of what a clone's documented commands read."""
    folder.mkdir(parents=True, exist_ok=True)
    for rel in SCRATCH_COPIES:
        dst = folder / rel
        if not dst.exists():
            shutil.copytree(ROOT / rel, dst, symlinks=False)
    (folder / "out").mkdir(exist_ok=True)
    return folder


def _env(scratch: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ARACMM_")}
    bindir = str(Path(sys.executable).parent)
    env["PATH"] = bindir + os.pathsep + env.get("PATH", "")
    env["OUT"] = str(scratch / "out")
    env["MPLBACKEND"] = "Agg"
    env["PYTHONHASHSEED"] = "0"
    return env


def run_blocks(blocks: list[Block], scratch: Path, timeout_s: float = 900) -> list[Failure]:
    """Run (or check) every block in order in ``scratch``; the failures, none if all is well."""
    make_scratch(scratch)
    env = _env(scratch)
    prelude: list[str] = []  # shell assignments seen so far (G="...")
    failures: list[Failure] = []
    for b, block in enumerate(blocks):
        where = f"{block.source}:{block.line}"
        if block.lang == "python":
            if block.runs:
                script = scratch / f"_doc_block_{b}.py"
                script.write_text(block.text + "\n", encoding="utf-8")
                r = subprocess.run([sys.executable, script.name], cwd=scratch, env=env,
                                   capture_output=True, text=True, timeout=timeout_s)  # fmt: skip
                if r.returncode != 0:
                    failures.append(Failure(where, f"python block exit {r.returncode}: "
                                            + _tail(r.stderr)))  # fmt: skip
            else:
                try:
                    compile(block.text, where, "exec")
                except SyntaxError as exc:
                    failures.append(Failure(where, f"python block does not compile: {exc}"))
            continue
        commands = []
        for cmd in block.commands():  # assignments (G="...") are kept for the later commands
            if re.fullmatch(r"[A-Za-z_]\w*=\S.*", cmd.text) and "&&" not in cmd.text:
                prelude.append(cmd.text)
            else:
                commands.append(cmd)
        expects = {e.command: e for e in block.expects}
        for e in block.expects:
            if not 1 <= e.command <= len(commands):
                failures.append(Failure(f"{block.source}:{e.line}", f"expect names command "
                                        f"{e.command} of {len(commands)}"))  # fmt: skip
        for k, cmd in enumerate(commands, 1):
            cwhere = f"{block.source}:{cmd.line}" if block.line > 1 else block.source
            if not block.runs:
                failures += [Failure(cwhere, f"{w} [{cmd.text}]") for w in
                             check_command(cmd.text, prelude, scratch, env)]  # fmt: skip
                continue
            script = "set -eo pipefail\n" + "\n".join(prelude) + "\n" + cmd.text + "\n"
            r = _run_once(script, cmd.text, scratch, env, timeout_s)
            exp = expects.get(k)
            want = int(exp.checks.get("exit", "0")) if exp else 0
            if r.returncode != want:
                failures.append(Failure(cwhere, f"exit {r.returncode} (expected {want}): "
                                        f"{cmd.text}\n{_tail(r.stderr)}"))  # fmt: skip
                continue
            for name in cmd.files:
                path = scratch / os.path.expandvars(name.replace("$OUT", env["OUT"]))
                if not path.exists():
                    failures.append(Failure(cwhere, f"{name} was not written: {cmd.text}"))
            if exp:
                failures += [Failure(f"{block.source}:{exp.line}", w)
                             for w in check_expect(exp, r.stdout, scratch)]  # fmt: skip
    return failures


#: Results of the commands that changed no file, by (script, the content of the files they
#: name): the same command on the same inputs in another document (or help text) is not run
#: again (:func:`_run_once`).
_RESULTS: dict[tuple[str, tuple[tuple[str, str], ...]], subprocess.CompletedProcess[str]] = {}


def _run_once(
    script: str, text: str, scratch: Path, env: dict[str, str], timeout_s: float
) -> subprocess.CompletedProcess[str]:
    """Run one command line; a line already run on the same input files that wrote nothing
    gives its recorded result instead. Lines with ``$`` (variables: paths outside what the key
    sees) are always run."""
    key = None
    if "$" not in text:
        inputs = _named_files(text, scratch)
        if inputs is not None:
            key = (script, inputs)
            if key in _RESULTS:
                return _RESULTS[key]
    before = _tree(scratch) if key is not None else None
    r = subprocess.run(["bash", "-c", script], cwd=scratch, env=env,
                       capture_output=True, text=True, timeout=timeout_s)  # fmt: skip
    if key is not None and _tree(scratch) == before:
        _RESULTS[key] = r
    return r


def _named_files(text: str, scratch: Path) -> tuple[tuple[str, str], ...] | None:
    """(name, sha256) of every word of ``text`` (or ``--opt=VALUE``'s value) that names a
    file in ``scratch``, and of the scratch's config files; None when the line does not split
    into words."""
    import hashlib

    try:
        words = shlex.split(text, comments=True)
    except ValueError:
        return None
    # the config files are read without being named (a qualification written into them
    # changes later results)
    out = [
        (str(f.relative_to(scratch)), hashlib.sha256(f.read_bytes()).hexdigest())
        for f in sorted((scratch / "configs").rglob("*"))
        if f.is_file()
    ]
    for w in words:
        for name in {w, w.partition("=")[2]} - {""}:
            path = scratch / name
            if path.is_file():
                out.append((name, hashlib.sha256(path.read_bytes()).hexdigest()))
    return tuple(sorted(out))


def _tree(folder: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``folder``: (size, mtime in ns), to tell whether a command wrote."""
    out = {}
    for dirpath, _, names in os.walk(folder):
        for n in names:
            st = os.stat(os.path.join(dirpath, n))
            out[os.path.join(dirpath, n)] = (st.st_size, st.st_mtime_ns)
    return out


def _tail(text: str, n: int = 6) -> str:
    return "\n".join(text.strip().splitlines()[-n:])


def check_expect(exp: Expect, stdout: str, scratch: Path) -> list[str]:
    out = []
    data = None
    for key, want in exp.checks.items():
        if key == "exit":
            continue
        if key == "file":
            if not (scratch / want).exists():
                out.append(f"{want} does not exist")
            continue
        if data is None:
            try:
                data = json.loads(stdout)
            except ValueError:
                return [f"command {exp.command} did not print JSON: {_tail(stdout, 3)}"]
        try:
            got = dig(data, key)
        except (KeyError, IndexError, TypeError):
            out.append(f"{key}: not in the JSON of command {exp.command}")
            continue
        if not matches(got, want):
            out.append(f"{key} is {got!r}, the text says {want}")
    return out


def dig(data: object, key: str) -> object:
    for part in key.split("."):
        data = data[int(part)] if isinstance(data, list) else data[part]  # type: ignore[index]
    return data


def matches(got: object, want: str) -> bool:
    """``got`` equals the figure ``want`` to its printed precision (or ``VALUE~TOL``)."""
    value, _, tol = want.partition("~")
    if isinstance(got, bool) or value in ("true", "false"):
        return str(got).lower() == value
    try:
        x = float(value)
    except ValueError:
        return str(got) == value
    if not isinstance(got, int | float):
        return False
    if tol:
        t = float(tol)
    else:
        decimals = len(value.split(".")[1]) if "." in value else 0
        t = 0.5 * 10.0**-decimals
    return abs(float(got) - x) <= t * (1 + 1e-9)


# -------------------------------------------------------------------------- checks (no run)


def check_command(text: str, prelude: list[str], scratch: Path, env: dict[str, str]) -> list[str]:
    """Syntax and arguments of one command line, without running it."""
    script = "\n".join(prelude) + "\n" + text + "\n"
    r = subprocess.run(["bash", "-n", "-c", script], capture_output=True, text=True)
    if r.returncode != 0:
        return [f"shell syntax: {_tail(r.stderr, 2)}"]
    variables = {"OUT": env["OUT"]}
    for a in prelude:
        name, _, value = a.partition("=")
        variables[name] = " ".join(shlex.split(value))
    problems = []
    for words in simple_commands(text, variables):
        if words[0] == "aracmm":
            msg = check_aracmm_args(words[1:])
            if msg:
                problems.append(msg)
        elif words[0] in ("python", "python3") and len(words) > 1 and words[1].endswith(".py"):
            problems += check_script_args(words[1:], scratch, env)
    return problems


def simple_commands(text: str, variables: dict[str, str]) -> Iterator[list[str]]:
    """The words of each simple command of a line (operators split, redirections dropped)."""
    lex = shlex.shlex(text, posix=True, punctuation_chars=";&|<>")
    lex.whitespace_split = True
    words: list[str] = []
    skip_next = False
    for tok in lex:
        if skip_next:
            skip_next = False
            continue
        if tok and set(tok) <= set(";&|"):
            if words:
                yield words
            words = []
            continue
        if tok and set(tok) <= set("<>"):
            skip_next = True
            continue
        m = re.fullmatch(r"\$\{?(\w+)\}?(.*)", tok)
        if m and m.group(1) in variables:
            value = variables[m.group(1)] + m.group(2)
            words += value.split() if " " in variables[m.group(1)] else [value]
        else:
            words.append(tok)
    if words:
        yield words


def check_aracmm_args(args: list[str]) -> str | None:
    """Parse ``aracmm ARGS`` with the real command line, invoking nothing; the error or None."""
    import click

    from aracmm.cli import main_group

    try:
        cmd: click.Command = main_group
        ctx = cmd.make_context("aracmm", list(args))
        while isinstance(cmd, click.Group):
            rest = [*getattr(ctx, "_protected_args", []), *ctx.args]
            if not rest:
                return "no command given"
            name, sub, rest = cmd.resolve_command(ctx, rest)
            if sub is None or name is None:
                return f"no command {rest[:1]}"
            cmd = sub
            ctx = cmd.make_context(name, rest, parent=ctx)
    except click.exceptions.Exit:
        return None  # --help, --version
    except click.ClickException as exc:
        return f"aracmm {' '.join(args[:2])}: {exc.format_message()}"
    return None


def check_script_args(args: list[str], scratch: Path, env: dict[str, str]) -> list[str]:
    script = scratch / args[0] if (scratch / args[0]).exists() else ROOT / args[0]
    if not script.exists():
        return [f"{args[0]} does not exist"]
    r = subprocess.run([sys.executable, str(script), "--help"], cwd=scratch, env=env,
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    if r.returncode != 0:
        return [f"{args[0]} --help failed: {_tail(r.stderr, 2)}"]
    return [f"{args[0]} has no option {a}" for a in args[1:]
            if a.startswith("--") and a.split("=")[0] not in r.stdout]  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    import tempfile

    argv = sys.argv[1:] if argv is None else argv
    blocks: list[Block] = []
    for a in argv:
        blocks += help_examples() if a == "--help-examples" else document_blocks(a)
    with tempfile.TemporaryDirectory(prefix="aracmm-doc-") as tmp:
        failures = run_blocks(blocks, Path(tmp))
    for f in failures:
        print(f)
    print(f"{len(blocks)} blocks, {len(failures)} failures")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
