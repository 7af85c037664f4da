"""Run the project's notebooks headless, without Jupyter: ``python notebooks/_run.py [NAME ...]``.

Each notebook's code cells are concatenated, in order, into one script that runs in a fresh Python
process with ``MPLBACKEND=Agg`` (figures are drawn, not shown), one BLAS/OpenMP thread, the repository
on ``PYTHONPATH`` and ``LMPCC_QUICK=1`` unless the caller's environment says otherwise. The working
directory is a scratch directory, so a notebook cannot depend on files next to it. This is what
``tests/test_notebooks.py`` does under ``-m slow``; the CLI prints the wall time of each notebook.

Only plain Python is supported in code cells (no ``%magics`` or ``!shell`` lines), so the notebooks
run the same in Jupyter and here.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

__all__ = ["Execution", "as_script", "code_cells", "execute", "notebooks"]


def notebooks() -> list[Path]:
    """The numbered notebooks ``NN_*.ipynb`` of this folder, in order."""
    return sorted(HERE.glob("[0-9][0-9]_*.ipynb"))


def code_cells(path: str | Path) -> list[str]:
    """Source of every code cell of the notebook at ``path``, in order."""
    nb = json.loads(Path(path).read_text(encoding="utf-8"))
    out = []
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            src = cell["source"]
            out.append(src if isinstance(src, str) else "".join(src))
    return out


def as_script(path: str | Path) -> str:
    """The code cells joined into one script, each preceded by a ``# %% cell k`` marker."""
    parts = [f"# %% cell {k}\n{src}\n" for k, src in enumerate(code_cells(path))]
    return f"# generated from {Path(path).name} by notebooks/_run.py\n" + "\n".join(parts)


@dataclass(frozen=True)
class Execution:
    """Outcome of :func:`execute`: exit code, wall time [s], captured output, the script's path."""

    returncode: int
    elapsed: float
    stdout: str
    stderr: str
    script: Path


def _environment() -> dict[str, str]:
    env = dict(os.environ)
    env["MPLBACKEND"] = "Agg"
    env.setdefault("LMPCC_QUICK", "1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return env


def execute(path: str | Path, workdir: str | Path, *, timeout: float = 900.0) -> Execution:
    """Run the notebook's code cells top to bottom in a fresh interpreter with ``workdir`` as cwd."""
    path, workdir = Path(path), Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    script = workdir / f"{path.stem}.py"
    script.write_text(as_script(path), encoding="utf-8")
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(script)], cwd=workdir, env=_environment(), capture_output=True,
                          text=True, timeout=timeout)
    return Execution(proc.returncode, time.perf_counter() - t0, proc.stdout, proc.stderr, script)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Run the lmpcc notebooks headless and report their wall time.")
    parser.add_argument("names", nargs="*", help="notebook file names or stems (default: all)")
    parser.add_argument("--verbose", action="store_true", help="print each notebook's output")
    args = parser.parse_args(argv)
    chosen = notebooks()
    if args.names:
        wanted = {Path(n).stem for n in args.names}
        unknown = wanted - {p.stem for p in chosen}
        if unknown:
            parser.error(f"unknown notebook(s): {', '.join(sorted(unknown))}")
        chosen = [p for p in chosen if p.stem in wanted]
    failed = 0
    for path in chosen:
        with tempfile.TemporaryDirectory(prefix="lmpcc_nb_") as tmp:
            res = execute(path, tmp)
        ok = res.returncode == 0
        failed += not ok
        print(f"{path.name}: {'ok' if ok else 'FAILED'} in {res.elapsed:.1f} s")
        if args.verbose or not ok:
            print(res.stdout)
            print(res.stderr, file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
