"""The docs name only what exists: every ``lmpcc.<...>`` dotted name and ``lmpcc/...`` path in backticks.

The pages are README.md, docs/*.md and notebooks/README.md. A dotted name is resolved as a reader would:
the longest prefix that imports as a module, then attributes of it (``lmpcc.models.save``,
``lmpcc.control.params.SolverParams.codegen``). A renamed module, class or field without the docs
following it fails here with the page, the line and the name.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "notebooks" / "README.md"]

CODE_SPAN = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
DOTTED = re.compile(r"(?<![\w./-])lmpcc(?:\.[A-Za-z_]\w*)+")
PATH = re.compile(r"(?<![\w./-])lmpcc/[\w./-]*\w")


def _spans(path: Path) -> list[tuple[int, str]]:
    """(line number, content) of every inline code span outside fenced blocks."""
    out, fenced = [], False
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if not fenced:
            out.extend((lineno, m.group(1)) for m in CODE_SPAN.finditer(line))
    return out


def cited(pattern: re.Pattern) -> list[tuple[str, int, str]]:
    """(page, line, name) of every match of ``pattern`` inside a code span, each name once per page."""
    found = []
    for page in PAGES:
        seen = set()
        for lineno, span in _spans(page):
            for m in pattern.finditer(span):
                name = m.group(0)
                if name not in seen:
                    seen.add(name)
                    found.append((page.relative_to(ROOT).as_posix(), lineno, name))
    return found


def _has(obj: object, attr: str) -> bool:
    if hasattr(obj, attr):
        return True
    # a dataclass field with a default_factory is not a class attribute, yet it is what the docs cite
    return dataclasses.is_dataclass(obj) and attr in {f.name for f in dataclasses.fields(obj)}


def resolve(name: str) -> str | None:
    """None when ``name`` is a module or an attribute chain of one; else what is missing."""
    parts = name.split(".")
    module, k = None, len(parts)
    while k > 0:
        try:
            module = importlib.import_module(".".join(parts[:k]))
            break
        except ModuleNotFoundError as exc:
            if exc.name is None or not ".".join(parts[:k]).startswith(exc.name):
                raise  # the module exists but one of its own imports is missing: not a docs error
            k -= 1
    obj: object = module
    for j in range(k, len(parts)):
        if not _has(obj, parts[j]):
            return f"{'.'.join(parts[:j])} has no {parts[j]!r}"
        obj = getattr(obj, parts[j], None)
    return None


NAMES = cited(DOTTED)
PATHS = cited(PATH)


def test_the_pages_cite_names():
    assert len(NAMES) > 50, "the pattern no longer finds the names the docs cite"
    assert any(page == "docs/architecture.md" for page, _, _ in NAMES)


@pytest.mark.parametrize("page,line,name", NAMES, ids=[f"{p}:{n}" for p, _, n in NAMES])
def test_cited_name_exists(page, line, name):
    missing = resolve(name)
    assert missing is None, f"{page}:{line}: `{name}` does not exist ({missing})"


@pytest.mark.parametrize("page,line,path", PATHS, ids=[f"{p}:{n}" for p, _, n in PATHS])
def test_cited_path_exists(page, line, path):
    assert (ROOT / path).exists(), f"{page}:{line}: `{path}` does not exist"


def test_resolve_names_what_is_missing():
    assert resolve("lmpcc.models.fit") is None
    assert resolve("lmpcc.models") is None
    assert resolve("lmpcc.sim.plant.PlantTruth") is None
    assert "no 'TrueState'" in resolve("lmpcc.sim.plant.TrueState")
    assert "lmpcc.models has no 'export'" in resolve("lmpcc.models.export")
