"""Every documented command runs as written (issue 21).

The commands and Python blocks of README.md, examples/README.md and docs/*.md, and the example
of every command's ``--help``, run in their documents' order in a scratch folder on the
simulator (``tests/doc_commands.py`` says what is extracted and how blocks are marked); exit
codes, the files the text says a command writes and the figures the text quotes (``expect``
markers) are checked. Blocks marked hardware, slow, manual, ci or fragment are checked for shell
syntax and their arguments only. The last tests show that the checker does fail on a broken
command, a wrong figure and a missing file.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from doc_commands import (
    DOCUMENTS,
    ROOT,
    check_aracmm_args,
    commands_without_example,
    document_blocks,
    help_examples,
    matches,
    parse_markdown,
    run_blocks,
    unmarked_command_lines,
)


@pytest.mark.parametrize("doc", DOCUMENTS)
def test_documented_commands_run_as_written(doc, tmp_path):
    failures = run_blocks(document_blocks(doc), tmp_path)
    assert not failures, "\n".join(map(str, failures))


def test_help_examples_run_as_written(tmp_path):
    blocks = help_examples()
    assert len({b.source for b in blocks}) >= 20  # every command has its example
    failures = run_blocks(blocks, tmp_path)
    assert not failures, "\n".join(map(str, failures))


def test_every_command_has_a_help_example():
    assert commands_without_example() == []


@pytest.mark.parametrize("doc", DOCUMENTS)
def test_no_command_hides_in_an_untagged_block(doc):
    """A block of commands must say what it is (sh, console, python) or that it is not one
    (text), so that nothing documented escapes the test."""
    assert unmarked_command_lines((ROOT / doc).read_text(encoding="utf-8")) == []


# ------------------------------------------------------------- the checker catches breakage


BROKEN = """\
# A tiny document

```sh
aracmm fk 0 -90 1.05 0 0 0 --json          # fine
aracmm fk 0 -90 1.05 0 0 0 --no-such-flag  # broken
```
"""


def test_a_broken_command_fails(tmp_path):
    failures = run_blocks(parse_markdown(BROKEN, "tiny.md"), tmp_path)
    assert len(failures) == 1 and "tiny.md:5" in str(failures[0])
    assert "exit 2" in failures[0].what and "--no-such-flag" in failures[0].what


def test_an_unreachable_example_fails(tmp_path):
    # the ik example issue 21 found: J6 would need -153.43 deg
    md = "```sh\naracmm ik 300 100 150 180 0 45 --near 0 -60 60 0 30 0\n```\n"
    failures = run_blocks(parse_markdown(md, "ik.md"), tmp_path)
    assert len(failures) == 1 and "J6" in failures[0].what


def test_a_broken_marked_command_fails_its_check(tmp_path):
    md = (
        "<!-- doc-test: hardware -->\n```sh\naracmm status --port /dev/ttyACM0 --jsn\n```\n"
        "<!-- doc-test: slow -->\n```sh\naracmm scan --rows x -o a.stl\n```\n"
        "<!-- doc-test: slow -->\n```sh\npython3 examples/reproduce_paper.py --quik\n```\n"
        "<!-- doc-test: fragment -->\n```python\ndef f(:\n```\n"
        "<!-- doc-test: hardware -->\n```sh\naracmm home --port /dev/ttyACM0\n```\n"
    )
    blocks = parse_markdown(md, "marked.md")
    assert [b.runs for b in blocks] == [False] * 5
    failures = [str(f) for f in run_blocks(blocks, tmp_path)]
    assert len(failures) == 4, failures
    assert "--jsn" in failures[0] and "'x'" in failures[1] and "--quik" in failures[2]
    assert "does not compile" in failures[3]


def test_a_wrong_figure_and_a_missing_file_fail(tmp_path):
    md = (
        "```sh\naracmm fk 0 -90 1.05 0 0 0 --json   # writes nothing.stl\n"
        "aracmm fk 0 -90 1.05 0 0 0 --json\n```\n"
        "<!-- doc-test: expect 2 x=123.4 -->\n"
    )
    failures = [str(f) for f in run_blocks(parse_markdown(md, "fig.md"), tmp_path)]
    assert len(failures) == 2, failures
    assert "nothing.stl was not written" in failures[0] and "x is " in failures[1]


def test_a_right_figure_passes(tmp_path):
    out = run_blocks(parse_markdown("```sh\naracmm fk 0 -90 1.05 0 0 0 --json\n```\n", "f.md"),
                     tmp_path)  # fmt: skip
    assert out == []
    import json
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "aracmm", "fk", "0", "-90", "1.05", "0", "0", "0",
                        "--json"], capture_output=True, text=True, check=True)  # fmt: skip
    x = json.loads(r.stdout)["x"]
    md = f"```sh\naracmm fk 0 -90 1.05 0 0 0 --json\n```\n<!-- doc-test: expect 1 x={x:.2f} -->\n"
    assert run_blocks(parse_markdown(md, "f.md"), tmp_path) == []


def test_figure_precision():
    assert matches(0.1924, "0.192") and matches(0.1915, "0.192")
    assert not matches(0.1926, "0.192") and not matches(0.19, "0.192")
    assert matches(0.21, "0.2~0.01") and not matches(0.22, "0.2~0.01")
    assert matches(True, "true") and matches(-153.43, "-153.43")


def test_argument_check_uses_the_real_command_line():
    assert check_aracmm_args(["fk", "0", "-90", "1.05", "0", "0", "0"]) is None
    assert check_aracmm_args(["asme-test", "sphere", "--center", "1", "2", "3", "--diameter",
                              "25", "--port", "sim://"]) is None  # fmt: skip
    assert "--nope" in (check_aracmm_args(["scan", "--nope"]) or "")  # unknown: refused
    assert check_aracmm_args(["asme-test", "cube"]) is not None
    assert check_aracmm_args(["scan", "--rows", "x"]) is not None


def test_marker_errors_are_loud():
    with pytest.raises(ValueError, match="unknown doc-test marker"):
        parse_markdown("<!-- doc-test: sloww -->\n```sh\nls\n```\n", "m.md")
    with pytest.raises(ValueError, match="text between"):
        parse_markdown("<!-- doc-test: slow -->\nprose\n```sh\nls\n```\n", "m.md")


def test_scratch_never_touches_the_checkout(tmp_path):
    """The scratch folder holds copies, so a documented generator writes there, not here."""
    from doc_commands import make_scratch

    s = make_scratch(tmp_path / "s")
    for rel in ("examples/wing/naca6409.stl", "configs/ar3.toml", "configs/sim/ballbar.toml"):
        p = s / rel
        assert p.is_file() and not p.is_symlink() and Path(p).resolve() != (ROOT / rel).resolve()


def test_the_world_lists_are_the_packages():
    """docs/link.md and ``aracmm sim --help`` name every world the package ships."""
    import re

    from click.testing import CliRunner

    from aracmm.cli import main_group
    from aracmm.config import data_path

    worlds = sorted(p.stem for p in data_path("sim").glob("*.toml"))
    assert len(worlds) >= 5
    row = next(ln for ln in (ROOT / "docs/link.md").read_text().splitlines()
               if ln.startswith("| `world=PATH`"))  # fmt: skip
    assert sorted(re.findall(r"`(\w+)`", row.split("by name:")[1].split(";")[0])) == worlds
    text = " ".join(CliRunner().invoke(main_group, ["sim", "--help"]).output.split())
    assert all(f"{w}," in text or f"{w})" in text for w in worlds)
