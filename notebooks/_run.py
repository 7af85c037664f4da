"""Run the project's notebooks headless, without Jupyter.

    python notebooks/_run.py [NAME ...]            run each notebook top to bottom, report its wall time
    python notebooks/_run.py --store [NAME ...]    run them and store outputs and figures in the .ipynb files
    python notebooks/_run.py --clear [NAME ...]    remove the stored outputs again

Each notebook runs in a fresh Python process with ``MPLBACKEND=Agg``, one BLAS/OpenMP thread, the
repository on ``PYTHONPATH`` and ``LMPCC_QUICK=1`` unless the caller's environment says otherwise. The
working directory is a scratch directory, so a notebook cannot depend on files next to it.

The plain run joins the code cells into one script (what ``tests/test_notebooks.py`` runs under
``-m slow``). ``--store`` executes the cells one by one in one namespace, as a Jupyter kernel does, and
records per cell what Jupyter would show: printed text (``stream``), the value of a last bare expression
(``execute_result``, with an HTML form when the value has one, e.g. a pandas DataFrame) and every figure
drawn (``display_data`` PNG, at ``plt.show()`` and at the end of the cell). A notebook is written back
only when every cell ran; a failing cell leaves the file as it was and the command exits 1. A notebook
runs in its own process group: past ``--timeout`` it is stopped together with every process it started
(notebook 04's study and its workers) and reported as failed. This needs neither Jupyter nor IPython: only
the standard library and matplotlib.

Only plain Python is supported in code cells (no ``%magics`` or ``!shell`` lines), so the notebooks
run the same in Jupyter and here.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
FIGURE_DPI = 80
"""Resolution of the stored figures [dpi]: legible, and a notebook stays well under a megabyte."""

__all__ = ["Execution", "as_script", "clear", "code_cells", "execute", "execute_cells", "notebooks", "store"]


def notebooks() -> list[Path]:
    """The numbered notebooks ``NN_*.ipynb`` of this folder, in order."""
    return sorted(HERE.glob("[0-9][0-9]_*.ipynb"))


def _read(path: str | Path) -> dict[str, Any]:
    return json.loads(Path(path).read_text(encoding="utf-8"))


def _write(path: str | Path, nb: dict[str, Any]) -> None:
    """The notebook as Jupyter writes it (one-space indent, UTF-8, final newline), replaced atomically."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(nb, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def code_cells(path: str | Path) -> list[str]:
    """Source of every code cell of the notebook at ``path``, in order."""
    out = []
    for cell in _read(path)["cells"]:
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
    """Outcome of :func:`execute` or :func:`execute_cells`: exit code, wall time [s], captured output, the
    script's path, and (:func:`execute_cells` only) the Jupyter outputs of each code cell that ran."""

    returncode: int
    elapsed: float
    stdout: str
    stderr: str
    script: Path
    outputs: list[list[dict[str, Any]]] | None = None


def _environment() -> dict[str, str]:
    env = dict(os.environ)
    env["MPLBACKEND"] = "Agg"
    env.setdefault("LMPCC_QUICK", "1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.setdefault("OMP_NUM_THREADS", "1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    return env


def _run_child(cmd: list[str], workdir: Path, timeout: float) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``cmd`` in its own process group. At the timeout, or when this process is
    interrupted, the whole group ends (SIGTERM, then SIGKILL after 30 s): a notebook's own subprocesses (the
    study of 04 and its workers) must not outlive it. A timeout is exit code 124 with the reason in stderr."""
    proc = subprocess.Popen(cmd, cwd=workdir, env=_environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)

    def end_group() -> tuple[str, str]:
        for sig, wait in ((signal.SIGTERM, 30.0), (signal.SIGKILL, None)):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                return proc.communicate(timeout=wait)
            except subprocess.TimeoutExpired:
                continue
        return proc.communicate()

    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        out, err = end_group()
        return 124, out, f"{err}\ntimed out after {timeout:.0f} s (--timeout)\n"
    except BaseException:
        end_group()
        raise
    return proc.returncode, out, err


def execute(path: str | Path, workdir: str | Path, *, timeout: float = 900.0) -> Execution:
    """Run the notebook's code cells as one script in a fresh interpreter, ``workdir`` its cwd."""
    path, workdir = Path(path), Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    script = workdir / f"{path.stem}.py"
    script.write_text(as_script(path), encoding="utf-8")
    t0 = time.perf_counter()
    code, out, err = _run_child([sys.executable, str(script)], workdir, timeout)
    return Execution(code, time.perf_counter() - t0, out, err, script)


def execute_cells(path: str | Path, workdir: str | Path, *, timeout: float = 900.0) -> Execution:
    """Run the notebook cell by cell in a fresh interpreter (``workdir`` as cwd) and collect each code cell's
    outputs in nbformat 4 form; a failing cell ends the run with an ``error`` output (returncode 1)."""
    path, workdir = Path(path).resolve(), Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    result = workdir / f"{path.stem}.outputs.json"
    t0 = time.perf_counter()
    code, out, err = _run_child([sys.executable, str(Path(__file__).resolve()), "--worker", str(path), str(result)],
                                workdir, timeout)
    elapsed = time.perf_counter() - t0
    outputs = json.loads(result.read_text(encoding="utf-8")) if result.is_file() else None
    return Execution(code, elapsed, out, err, path, outputs)


def _lines(text: str) -> list[str]:
    return text.splitlines(keepends=True)


def store(path: str | Path, outputs: list[list[dict[str, Any]]]) -> None:
    """Write ``outputs`` (one list per code cell) into the notebook at ``path``, counting executions 1..n."""
    nb = _read(path)
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    if len(outputs) != len(code):
        raise ValueError(f"{Path(path).name}: {len(outputs)} cell outputs for {len(code)} code cells")
    for k, (cell, outs) in enumerate(zip(code, outputs), 1):
        cell["execution_count"] = k
        cell["outputs"] = [dict(o, execution_count=k) if o["output_type"] == "execute_result" else o
                           for o in outs]
    _write(path, nb)


def clear(path: str | Path) -> bool:
    """Remove every stored output of the notebook at ``path``; True when it held any."""
    nb = _read(path)
    held = False
    for cell in nb["cells"]:
        if cell["cell_type"] == "code":
            held = held or bool(cell["outputs"]) or cell["execution_count"] is not None
            cell["outputs"], cell["execution_count"] = [], None
    if held:
        _write(path, nb)
    return held


# ----------------------------------------------------------------------------------------------------
# the worker: runs inside the fresh interpreter that execute_cells starts
class _Recorder:
    """The outputs of the running cell, in the order Jupyter shows them."""

    def __init__(self) -> None:
        self.outputs: list[dict[str, Any]] = []

    def text(self, name: str, s: str) -> None:
        last = self.outputs[-1] if self.outputs else None
        if last is not None and last["output_type"] == "stream" and last["name"] == name:
            last["text"] += s
        else:
            self.outputs.append({"output_type": "stream", "name": name, "text": s})

    def figures(self) -> None:
        import base64
        import io

        import matplotlib.pyplot as plt

        for num in plt.get_fignums():
            fig = plt.figure(num)
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=FIGURE_DPI, bbox_inches="tight")
            self.outputs.append({
                "output_type": "display_data",
                "data": {"image/png": base64.b64encode(buf.getvalue()).decode("ascii") + "\n",
                         "text/plain": _lines(repr(fig))},
                "metadata": {},
            })
        plt.close("all")

    def value(self, value: Any) -> None:
        data = {"text/plain": _lines(repr(value))}
        html = getattr(value, "_repr_html_", None)
        if callable(html):
            rendered = html()
            if rendered:
                data["text/html"] = _lines(rendered)
        self.outputs.append({"output_type": "execute_result", "data": data, "metadata": {}})

    def finish(self) -> list[dict[str, Any]]:
        for o in self.outputs:
            if o["output_type"] == "stream":
                o["text"] = _lines(o["text"])
        return self.outputs


class _Stream:
    """A text stream (stdout or stderr) whose writes go to the current cell's recorder."""

    def __init__(self, name: str, holder: list[_Recorder]) -> None:
        self.name, self._holder = name, holder

    def write(self, s: str) -> int:
        if s:
            self._holder[0].text(self.name, s)
        return len(s)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False


def _worker(notebook: str, result: str) -> int:
    import ast
    import contextlib
    import traceback

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    holder = [_Recorder()]
    plt.show = lambda *args, **kwargs: holder[0].figures()  # what the inline backend does at show()
    namespace: dict[str, Any] = {"__name__": "__main__"}
    done: list[list[dict[str, Any]]] = []
    status = 0
    for k, src in enumerate(code_cells(notebook)):
        holder[0] = rec = _Recorder()
        where = f"<{Path(notebook).name} cell {k}>"
        try:
            with contextlib.redirect_stdout(_Stream("stdout", holder)), \
                    contextlib.redirect_stderr(_Stream("stderr", holder)):
                tree = ast.parse(src, filename=where)
                last = tree.body.pop() if tree.body and isinstance(tree.body[-1], ast.Expr) else None
                exec(compile(tree, where, "exec"), namespace)
                value = None
                if last is not None:
                    value = eval(compile(ast.Expression(last.value), where, "eval"), namespace)
            if value is not None:
                rec.value(value)
            rec.figures()  # figures left open at the end of the cell, as in Jupyter
        except BaseException as exc:  # noqa: BLE001 -- recorded as the cell's error, like a kernel does
            rec.figures()
            tb = traceback.format_exception(type(exc), exc, exc.__traceback__.tb_next)
            rec.outputs.append({"output_type": "error", "ename": type(exc).__name__, "evalue": str(exc),
                                "traceback": [line.rstrip("\n") for line in tb]})
            print(f"{Path(notebook).name}: cell {k} raised {type(exc).__name__}: {exc}", file=sys.__stderr__)
            print("".join(tb), file=sys.__stderr__)
            status = 1
        done.append(rec.finish())
        if status:
            break
    Path(result).write_text(json.dumps(done), encoding="utf-8")
    return status


# ----------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--worker"]:
        return _worker(*argv[1:3])
    parser = argparse.ArgumentParser(description="Run the lmpcc notebooks headless (module docstring).")
    parser.add_argument("names", nargs="*", help="notebook file names or stems (default: all)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--store", action="store_true",
                      help="execute cell by cell and store the outputs and figures in the notebooks")
    mode.add_argument("--clear", action="store_true", help="remove the stored outputs")
    parser.add_argument("--verbose", action="store_true", help="print each notebook's output")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per notebook (default 900)")
    args = parser.parse_args(argv)
    chosen = notebooks()
    if args.names:
        wanted = {Path(n).stem for n in args.names}
        unknown = wanted - {p.stem for p in chosen}
        if unknown:
            parser.error(f"unknown notebook(s): {', '.join(sorted(unknown))}")
        chosen = [p for p in chosen if p.stem in wanted]
    if args.clear:
        for path in chosen:
            print(f"{path.name}: {'cleared' if clear(path) else 'had no outputs'}")
        return 0
    failed = 0
    for path in chosen:
        with tempfile.TemporaryDirectory(prefix="lmpcc_nb_") as tmp:
            if args.store:
                res = execute_cells(path, tmp, timeout=args.timeout)
            else:
                res = execute(path, tmp, timeout=args.timeout)
        ok = res.returncode == 0
        failed += not ok
        if ok and args.store:
            store(path, res.outputs)
        what = "stored" if ok and args.store else ("ok" if ok else "FAILED")
        print(f"{path.name}: {what} in {res.elapsed:.1f} s")
        if args.verbose or not ok:
            print(res.stdout)
            print(res.stderr, file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
