"""The docs name only what exists: every ``lmpcc.<...>`` dotted name and ``lmpcc/...`` path in backticks.

The pages are README.md, docs/*.md and notebooks/README.md. A dotted name is resolved as a reader would:
the longest prefix that imports as a module, then attributes of it (``lmpcc.models.save``,
``lmpcc.control.params.SolverParams.codegen``). A member cited on a bare class name (``SolverParams.rti``,
``MPCCFormulation.assembly.stage_problems``) is checked on every lmpcc class of that name: a class
attribute, a dataclass field or an attribute its methods assign (``self.assembly = ...``; the chain ends
there, since the attribute's type is not known). A renamed module, class or field without the docs
following it fails here with the page, the line and the name.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.util
import inspect
import pkgutil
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
BARE = re.compile(r"(?<![\w./-])[A-Z]\w*(?:\.[A-Za-z_]\w*)+")


@functools.cache
def lmpcc_classes() -> dict[str, list[type]]:
    """Every class defined in an lmpcc module, by its name."""
    import lmpcc

    found: dict[str, list[type]] = {}
    for info in pkgutil.walk_packages(lmpcc.__path__, "lmpcc."):
        if info.name == "lmpcc.__main__":
            continue
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if inspect.isclass(obj) and obj.__module__ == info.name:
                found.setdefault(name, []).append(obj)
    return found


def _assigned(cls: type, attr: str) -> bool:
    """Whether a method of ``cls`` (or of an lmpcc base class) assigns ``self.<attr>``."""
    pattern = re.compile(rf"self\.{attr}\s*(?::[^=\n]+)?=(?!=)")
    for base in cls.__mro__:
        if base.__module__.startswith("lmpcc") and pattern.search(inspect.getsource(base)):
            return True
    return False


def resolve_member(cls: type, chain: list[str]) -> str | None:
    """None when ``cls.<chain>`` exists (module docstring); else what is missing."""
    obj: object = cls
    for j, attr in enumerate(chain):
        if _has(obj, attr):
            obj = getattr(obj, attr, None)
            continue
        if j == 0 and _assigned(cls, attr):
            return None
        return f"{'.'.join([cls.__name__, *chain[:j]])} has no {attr!r}"
    return None


def bare_cited() -> list[tuple[str, int, str]]:
    """The cited names that start with the name of an lmpcc class."""
    classes = lmpcc_classes()
    return [(p, n, name) for p, n, name in cited(BARE) if name.split(".")[0] in classes]


BARE_NAMES = bare_cited()


def test_the_pages_cite_names():
    assert len(NAMES) > 50, "the pattern no longer finds the names the docs cite"
    assert any(page == "docs/architecture.md" for page, _, _ in NAMES)


@pytest.mark.parametrize("page,line,name", NAMES, ids=[f"{p}:{n}" for p, _, n in NAMES])
def test_cited_name_exists(page, line, name):
    missing = resolve(name)
    assert missing is None, f"{page}:{line}: `{name}` does not exist ({missing})"


@pytest.mark.parametrize("page,line,name", BARE_NAMES, ids=[f"{p}:{n}" for p, _, n in BARE_NAMES])
def test_cited_member_of_a_class_exists(page, line, name):
    first, *chain = name.split(".")
    missing = [resolve_member(cls, chain) for cls in lmpcc_classes()[first]]
    assert None in missing, f"{page}:{line}: `{name}` does not exist ({'; '.join(missing)})"


@pytest.mark.parametrize("page,line,path", PATHS, ids=[f"{p}:{n}" for p, _, n in PATHS])
def test_cited_path_exists(page, line, path):
    assert (ROOT / path).exists(), f"{page}:{line}: `{path}` does not exist"


def test_resolve_names_what_is_missing():
    assert resolve("lmpcc.models.fit") is None
    assert resolve("lmpcc.models") is None
    assert resolve("lmpcc.sim.plant.PlantTruth") is None
    assert "no 'TrueState'" in resolve("lmpcc.sim.plant.TrueState")
    assert "lmpcc.models has no 'export'" in resolve("lmpcc.models.export")


def test_resolve_member_names_what_is_missing():
    from lmpcc.control.mpcc import MPCCFormulation
    from lmpcc.control.params import SolverParams

    assert resolve_member(SolverParams, ["rti"]) is None
    assert resolve_member(SolverParams, ["codegen"]) is None            # a dataclass field
    assert resolve_member(MPCCFormulation, ["assembly", "stage_problems"]) is None  # assigned in __init__
    assert "MPCCFormulation has no 'stage_problems'" in resolve_member(MPCCFormulation, ["stage_problems"])
    assert len(BARE_NAMES) > 20, "the pattern no longer finds the class members the docs cite"


# ---- the package table of docs/architecture.md against the imports in the source ---------------------
ARCHITECTURE = ROOT / "docs" / "architecture.md"


def _code_metrics():
    spec = importlib.util.spec_from_file_location("lmpcc_code_metrics", ROOT / "scripts" / "code_metrics.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def documented_packages() -> list[tuple[tuple[str, ...], set[str]]]:
    """(packages of the row, the lmpcc packages it imports) of each row of the package table, in order."""
    rows, inside = [], False
    for line in ARCHITECTURE.read_text(encoding="utf-8").splitlines():
        if line.startswith("| package | holds | imports |"):
            inside = True
            continue
        if inside and not line.startswith("|"):
            break
        if inside and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            packages = tuple(DOTTED.findall(cells[0]))
            rows.append((packages, set(DOTTED.findall(cells[-1]))))
    return rows


def _dynamic_imports(tree) -> set[str]:
    """Modules named to ``importlib.import_module`` by a string, or by an f-string's constant prefix."""
    import ast

    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module" and node.args:
            arg = node.args[0]
            if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                out.add(arg.value)
            elif isinstance(arg, ast.JoinedStr) and arg.values and isinstance(arg.values[0], ast.Constant):
                out.add(arg.values[0].value.rstrip("."))
    return out


def actual_package_imports(rows: list[tuple[str, ...]]) -> dict[tuple[str, ...], set[str]]:
    """Per row, the row packages its modules import (every import, deferred ones too; ``TYPE_CHECKING``
    blocks left out, as ``scripts/code_metrics.py`` counts them)."""
    import ast

    metrics = _code_metrics()
    mods = {n: p for n, p in metrics.modules(ROOT).items() if n not in ("lmpcc", "lmpcc.__main__")}

    def row_of(module: str) -> tuple[str, ...]:
        best = max((pkg for row in rows for pkg in row if module == pkg or module.startswith(pkg + ".")),
                   key=len, default=None)
        assert best is not None, f"module {module} belongs to no row of the package table in {ARCHITECTURE.name}"
        return next(row for row in rows if best in row)

    found: dict[tuple[str, ...], set[str]] = {row: set() for row in rows}
    for name, path in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        deps = metrics.imports(tree, name, path.name == "__init__.py") | _dynamic_imports(tree)
        here = row_of(name)
        for dep in deps:
            while dep not in mods and "." in dep:
                dep = dep.rsplit(".", 1)[0]
            if dep in mods and row_of(dep) != here:
                found[here].add(row_of(dep)[0])
    return found


def test_the_package_table_names_every_import():
    rows = documented_packages()
    assert len(rows) >= 15, f"the package table of {ARCHITECTURE.name} was not found"
    actual = actual_package_imports([packages for packages, _ in rows])
    for packages, documented in rows:
        assert documented == actual[packages], (
            f"{ARCHITECTURE.name}: row {', '.join(packages)} documents the imports {sorted(documented)}, the "
            f"source has {sorted(actual[packages])}")


def test_imports_go_one_way_down_the_table():
    rows = documented_packages()
    order = {pkg: k for k, (packages, _) in enumerate(rows) for pkg in packages}
    for k, (packages, documented) in enumerate(rows):
        upward = sorted(pkg for pkg in documented if order[pkg] >= k)
        assert not upward, f"{', '.join(packages)} imports {upward}, which are not above it in the table"


def _module_imports(prefix: str) -> dict[str, set[str]]:
    """Every import (top-level names of third-party packages, dotted names of lmpcc's) of each module under
    ``prefix``."""
    import ast

    metrics = _code_metrics()
    out = {}
    for name, path in metrics.modules(ROOT).items():
        if name == prefix or name.startswith(prefix + "."):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            out[name] = metrics.imports(tree, name, path.name == "__init__.py") | _dynamic_imports(tree)
    return out


def test_models_know_neither_casadi_nor_cars():
    """architecture.md: lmpcc.models imports neither CasADi nor lmpcc.vehicle."""
    for name, deps in _module_imports("lmpcc.models").items():
        bad = sorted(d for d in deps if d.split(".")[0] == "casadi" or d.startswith(("lmpcc.vehicle", "lmpcc.sim")))
        assert not bad, f"{name} imports {bad}"


def test_only_the_learned_door_of_control_imports_learn_and_export():
    """architecture.md: lmpcc.control.learned alone of lmpcc.control imports lmpcc.learn and lmpcc.export."""
    for name, deps in _module_imports("lmpcc.control").items():
        if name.startswith("lmpcc.control.learned"):
            continue
        bad = sorted(d for d in deps if d.startswith(("lmpcc.learn", "lmpcc.export")))
        assert not bad, f"{name} imports {bad}"
