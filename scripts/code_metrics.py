"""The code-shape numbers issue 19 asks for, measured on a source tree.

``python scripts/code_metrics.py [ROOT] [--json FILE]`` prints:

- the lines of every command module (a module with a ``register(subparsers)`` function);
- the functions longer than 80 lines (name, file, lines), longest first;
- import circles among lmpcc's modules (every import, deferred ones inside functions too, since they tie
  the modules as much; ``TYPE_CHECKING`` blocks excluded);
- README.md's lines;
- docstrings that carry measurement logs: a docstring is counted when it holds a timing (``ms``, ``s`` after
  a number), "Measured" or "measured (" -- a heuristic, printed with file and line so it can be checked.

With ``--json`` the same numbers go to FILE (keys: ``command_modules`` {path: lines}, ``long_functions``
[[qualname, path, lines]], ``circles`` [[module, ...]], ``readme_lines``, ``docstring_logs`` [[path, line,
excerpt]]).
"""

from __future__ import annotations

import argparse
import ast
import json
import re
import sys
from pathlib import Path

LOG = re.compile(r"(\bMeasured\b|\bmeasured \(|\d(\.\d+)?\s?ms\b|\d\.\d+\s?s\b)")


def modules(root: Path) -> dict[str, Path]:
    out = {}
    for path in sorted((root / "lmpcc").rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imports(tree: ast.Module, name: str, is_pkg: bool) -> set[str]:
    found: set[str] = set()

    def visit(nodes: list[ast.AST]) -> None:
        for node in nodes:
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                continue
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                    pkg = pkg[: len(pkg) - node.level + 1]
                    base = ".".join(pkg + ([base] if base else []))
                found.add(base)
                found.update(f"{base}.{a.name}" for a in node.names)
            else:
                visit(list(ast.iter_child_nodes(node)))

    visit(tree.body)
    return found


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    sys.setrecursionlimit(10000)

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            strong(v)
    return out


def measure(root: Path) -> dict:
    mods = modules(root)
    graph: dict[str, set[str]] = {}
    long_functions = []
    logs = []
    for name, path in mods.items():
        tree = ast.parse(path.read_text())
        deps = imports(tree, name, path.name == "__init__.py")
        # a package's __init__ is not an edge to each submodule it happens to share a prefix with
        graph[name] = {d for d in deps if d in mods and d != name and not name.startswith(d + ".")}
        rel = str(path.relative_to(root))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 80:
                    long_functions.append([node.name, rel, n])
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
                doc = ast.get_docstring(node, clean=False)
                if doc and LOG.search(doc):
                    line = getattr(node, "lineno", 1)
                    logs.append([rel, line, LOG.search(doc).group(0)])
    long_functions.sort(key=lambda r: -r[2])
    command_modules = {str(p.relative_to(root)): len(p.read_text().splitlines())
                       for p in mods.values() if re.search(r"^def register\(", p.read_text(), re.M)}
    readme = root / "README.md"
    return {
        "command_modules": command_modules,
        "long_functions": long_functions,
        "circles": circles(graph),
        "readme_lines": len(readme.read_text().splitlines()) if readme.exists() else None,
        "docstring_logs": logs,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", nargs="?", default=str(Path(__file__).resolve().parents[1]))
    ap.add_argument("--json", help="write the numbers here")
    args = ap.parse_args()
    m = measure(Path(args.root))
    cm = m["command_modules"]
    print(f"command modules: {len(cm)}, {sum(cm.values())} lines, largest {max(cm.values(), default=0)}")
    for p, n in sorted(cm.items(), key=lambda kv: -kv[1]):
        print(f"  {n:5d}  {p}")
    print(f"functions over 80 lines: {len(m['long_functions'])}")
    for f, p, n in m["long_functions"]:
        print(f"  {n:5d}  {p}:{f}")
    print(f"import circles: {len(m['circles'])}")
    for c in m["circles"]:
        print("  " + " <-> ".join(c))
    print(f"README.md lines: {m['readme_lines']}")
    print(f"docstrings with measurement logs: {len(m['docstring_logs'])}")
    for p, line, what in m["docstring_logs"]:
        print(f"  {p}:{line}  {what!r}")
    if args.json:
        Path(args.json).write_text(json.dumps(m, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
