"""README.md's examples are true: every ```python block runs, every ``lmpcc`` command line parses.

Each ```python block of README.md (and of docs/*.md) runs on its own in a fresh interpreter of this
project's Python, in a scratch directory that sees the repository's ``tests`` folder (the examples may
read the committed model folders in ``tests/data``), with one BLAS thread and ``MPLBACKEND=Agg``.

Every command line of a ```bash / ```sh block and of a command table (first column) in these pages that
calls ``lmpcc`` (or ``.venv/bin/lmpcc``) goes through the real parser (``lmpcc.cli.build_parser``): the
subcommand and every flag must exist and every value must convert; nothing is run. The two commands are
checked against what ``.ci/run`` and ``scripts/bootstrap`` do.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
TIMEOUT_S = 240.0
"""Per example; each is meant to take seconds to a minute on the project's two shared cores."""

FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```", re.M | re.S)
LMPCC = re.compile(r"^(?:\S*/)?lmpcc$")


def blocks(path: Path, languages: tuple[str, ...]) -> list[tuple[int, str]]:
    """(first line, source) of every fenced block of one of ``languages``."""
    text = path.read_text(encoding="utf-8")
    return [(text.count("\n", 0, m.start()) + 2, m.group(2))
            for m in FENCE.finditer(text) if m.group(1) in languages]


def command_lines(source: str) -> list[list[str]]:
    """The ``lmpcc`` invocations of a shell block: continuations joined, comments dropped, split at
    ``&&``, ``||``, ``;`` and ``|``; the environment assignments in front of a command skipped."""
    found = []
    for line in source.replace("\\\n", " ").splitlines():
        words = shlex.split(line, comments=True)
        command: list[str] = []
        for word in [*words, ";"]:
            if word in ("&&", "||", ";", "|"):
                while command and re.match(r"^\w+=", command[0]):
                    command.pop(0)
                if command and LMPCC.match(command[0]):
                    found.append(command[1:])
                command = []
            else:
                command.append(word)
    return found


def table_commands(path: Path) -> list[list[str]]:
    """The ``lmpcc ...`` code spans of the first column of the page's tables."""
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        m = re.match(r"^\|\s*`(lmpcc [^`]+)`", line)
        if m:
            out.append(shlex.split(m.group(1))[1:])
    return out


PYTHON = [(p, line, src) for p in PAGES for line, src in blocks(p, ("python",))]
SHELL = [(p, argv) for p in PAGES for _, src in blocks(p, ("bash", "sh", "shell"))
         for argv in command_lines(src)]
TABLE = [(p, argv) for p in PAGES for argv in table_commands(p)]


def _id(page: Path, line: int) -> str:
    return f"{page.relative_to(ROOT).as_posix()}:{line}"


def test_readme_is_a_front_door():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines (a front door: at most 150)"
    assert sum(p == README for p, _, _ in PYTHON) >= 3, "README shows the three Python jobs"


@pytest.mark.parametrize("page,line,source", PYTHON, ids=[_id(p, n) for p, n, _ in PYTHON])
def test_python_example_runs(page, line, source, tmp_path):
    (tmp_path / "tests").symlink_to(ROOT / "tests", target_is_directory=True)
    script = tmp_path / "example.py"
    script.write_text(source, encoding="utf-8")
    env = dict(os.environ, MPLBACKEND="Agg", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1",
               MKL_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, f"{_id(page, line)}: the example failed:\n{proc.stderr[-4000:]}"


def _parse(argv: list[str], page: Path) -> None:
    from lmpcc.cli import build_parser

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = build_parser().parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"{page.relative_to(ROOT)}: `lmpcc {shlex.join(argv)}` does not parse (exit {exc.code}): "
                    f"{err.getvalue().strip()}")
    assert getattr(args, "func", None) is not None, \
        f"{page.relative_to(ROOT)}: `lmpcc {shlex.join(argv)}` names no command"


def _cid(page: Path, argv: list[str]) -> str:
    return f"{page.relative_to(ROOT).as_posix()}:{' '.join(argv[:1])}"


def test_readme_shows_commands():
    assert any(p == README for p, _ in SHELL) and sum(p == README for p, _ in TABLE) >= 9


@pytest.mark.parametrize("page,argv", SHELL, ids=[_cid(p, a) for p, a in SHELL])
def test_shell_command_parses(page, argv):
    _parse(argv, page)


@pytest.mark.parametrize("page,argv", TABLE, ids=[_cid(p, a) for p, a in TABLE])
def test_table_command_parses(page, argv):
    _parse(argv, page)


def test_readme_table_lists_every_command_once():
    from lmpcc.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    listed = [argv[0] for p, argv in TABLE if p == README]
    assert sorted(listed) == sorted(sub.choices), "README's command table lists each command once"


def test_the_two_commands_are_what_ci_and_bootstrap_run():
    text = README.read_text(encoding="utf-8")
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    bootstrap = (ROOT / "scripts" / "bootstrap").read_text(encoding="utf-8")
    assert "bash scripts/bootstrap && .venv/bin/lmpcc reproduce --quick --out results/quick" in text
    assert "bash scripts/bootstrap test && .venv/bin/python -m pytest" in text
    assert "bash scripts/bootstrap test" in ci and ".venv/bin/python -m pytest" in ci
    assert 'test) spec=".[test]"' in bootstrap and 'venv="${LMPCC_VENV:-$here/.venv}"' in bootstrap
    assert "torch==2.13.0" in bootstrap and "torch 2.13.0" in text


def test_command_lines_are_found():
    src = "# c\nA=1 .venv/bin/lmpcc sweep --x 1 \\\n  --y 2 && echo\nbash s && lmpcc train --out m  # c\n"
    assert command_lines(src) == [["sweep", "--x", "1", "--y", "2"], ["train", "--out", "m"]]
