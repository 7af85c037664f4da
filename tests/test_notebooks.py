"""The notebooks: valid nbformat-4 JSON whose code cells compile (fast), and that run top to bottom (slow).

A notebook is committed either without outputs or executed whole by ``python notebooks/_run.py --store``:
every code cell counted 1..n in order, with nbformat-4 outputs and no error. The executor itself is tested
on a small notebook of its own (fast). The slow test executes each notebook's code cells in order in a
fresh interpreter with ``MPLBACKEND=Agg`` and a scratch working directory (``notebooks/_run.py``), i.e. what
a user gets from "Run All".
"""

from __future__ import annotations

import base64
import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
EXPECTED = ("01_vehicle_models.ipynb", "02_mismatch_models.ipynb", "03_closed_loop_mpcc.ipynb", "04_reproduce.ipynb")
NOTEBOOKS = [NB_DIR / name for name in EXPECTED]
BUDGET_S = {"04_reproduce.ipynb": 900.0}
"""Wall-time budgets [s] other than the default 240 s: 04 runs the whole quick study (< 10 min on 2 cores)."""
ids = [p.stem for p in NOTEBOOKS]

# nbformat 4 cell schema: required and allowed keys per cell type (no additional properties).
REQUIRED = {
    "code": {"cell_type", "metadata", "source", "execution_count", "outputs"},
    "markdown": {"cell_type", "metadata", "source"},
    "raw": {"cell_type", "metadata", "source"},
}
OPTIONAL = {"code": {"id"}, "markdown": {"id", "attachments"}, "raw": {"id", "attachments"}}
CELL_ID = re.compile(r"^[a-zA-Z0-9-_]{1,64}$")
# nbformat 4 output schema: required keys per output type
OUTPUT_KEYS = {
    "stream": {"output_type", "name", "text"},
    "display_data": {"output_type", "data", "metadata"},
    "execute_result": {"output_type", "data", "metadata", "execution_count"},
}


def _load(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def _source(cell: dict) -> str:
    src = cell["source"]
    return src if isinstance(src, str) else "".join(src)


def test_the_numbered_notebooks_are_the_documented_ones():
    assert sorted(p.name for p in NB_DIR.glob("[0-9][0-9]_*.ipynb")) == list(EXPECTED)


def _text(value) -> str:
    return value if isinstance(value, str) else "".join(value)


def check_outputs(cells: list[dict], name: str) -> None:
    """No outputs at all, or a whole run: execution counts 1..n and valid outputs without an error."""
    code = [c for c in cells if c["cell_type"] == "code"]
    if all(c["outputs"] == [] and c["execution_count"] is None for c in code):
        return
    counts = [c["execution_count"] for c in code]
    assert counts == list(range(1, len(code) + 1)), \
        f"{name}: execution counts {counts} (run it whole: notebooks/_run.py --store)"
    for k, cell in enumerate(code):
        for out in cell["outputs"]:
            kind = out.get("output_type")
            where = f"{name} code cell {k}"
            assert kind != "error", f"{where}: stored an error: {out.get('ename')}: {out.get('evalue')}"
            assert kind in OUTPUT_KEYS and set(out) == OUTPUT_KEYS[kind], f"{where}: output {sorted(out)}"
            if kind == "stream":
                assert out["name"] in ("stdout", "stderr") and _text(out["text"]), where
            else:
                assert out["data"] and all(isinstance(v, (str, list)) for v in out["data"].values()), where
                if kind == "execute_result":
                    assert out["execution_count"] == cell["execution_count"], where


@pytest.mark.parametrize("path", NOTEBOOKS, ids=ids)
def test_notebook_is_valid_nbformat4(path):
    nb = _load(path)
    assert set(nb) == {"cells", "metadata", "nbformat", "nbformat_minor"}
    assert nb["nbformat"] == 4
    minor = nb["nbformat_minor"]
    assert isinstance(minor, int) and minor >= 0
    assert isinstance(nb["metadata"], dict)
    assert nb["metadata"]["kernelspec"]["language"] == "python"
    cells = nb["cells"]
    assert isinstance(cells, list) and 10 <= len(cells) <= 20, f"{len(cells)} cells (keep notebooks short)"
    seen_ids = set()
    for k, cell in enumerate(cells):
        where = f"{path.name} cell {k}"
        kind = cell.get("cell_type")
        assert kind in REQUIRED, f"{where}: cell_type {kind!r}"
        keys = set(cell)
        assert REQUIRED[kind] <= keys, f"{where}: missing {REQUIRED[kind] - keys}"
        extra = keys - REQUIRED[kind] - OPTIONAL[kind]
        assert not extra, f"{where}: unknown keys {extra}"
        assert isinstance(cell["metadata"], dict), where
        src = cell["source"]
        assert isinstance(src, str) or (isinstance(src, list) and all(isinstance(s, str) for s in src)), where
        assert _source(cell).strip(), f"{where}: empty cell"
        if minor >= 5:  # cell ids are required from nbformat 4.5 on, unique within the notebook
            assert CELL_ID.match(cell.get("id", "")), f"{where}: id {cell.get('id')!r}"
            assert cell["id"] not in seen_ids, f"{where}: duplicate id {cell['id']!r}"
            seen_ids.add(cell["id"])
        if kind == "code":
            assert isinstance(cell["outputs"], list), where
    assert cells[0]["cell_type"] == "markdown" and _source(cells[0]).startswith("# "), "title cell first"
    kinds = [c["cell_type"] for c in cells]
    assert kinds.count("markdown") >= 5 and kinds.count("code") >= 5
    check_outputs(cells, path.name)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=ids)
def test_code_cells_compile_as_plain_python(path):
    for k, cell in enumerate(_load(path)["cells"]):
        if cell["cell_type"] == "code":
            src = _source(cell)
            compile(src, f"{path.name}[cell {k}]", "exec")  # SyntaxError names the cell
            magic = [ln for ln in src.splitlines() if ln.lstrip().startswith(("%", "!"))]
            assert not magic, f"{path.name} cell {k}: IPython-only lines {magic}"


def test_readme_documents_every_notebook_and_how_to_run():
    text = (NB_DIR / "README.md").read_text(encoding="utf-8")
    for name in EXPECTED:
        assert name in text
    assert "pip install jupyter" in text and "jupyter lab" in text
    assert "python notebooks/_run.py --store" in text


def _runner():
    spec = importlib.util.spec_from_file_location("lmpcc_notebook_runner", NB_DIR / "_run.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their module through sys.modules
    spec.loader.exec_module(module)
    return module


def test_runner_concatenates_the_code_cells_in_order():
    runner = _runner()
    path = NOTEBOOKS[0]
    cells = [_source(c) for c in _load(path)["cells"] if c["cell_type"] == "code"]
    script = runner.as_script(path)
    positions = [script.index(src) for src in cells]
    assert positions == sorted(positions)
    compile(script, path.name, "exec")


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=ids)
def test_notebook_runs_top_to_bottom(path, tmp_path):
    budget = BUDGET_S.get(path.name, 240.0)
    res = _runner().execute(path, tmp_path, timeout=max(900, 1.5 * budget))
    assert res.returncode == 0, f"{path.name} failed after {res.elapsed:.0f} s:\n{res.stderr[-6000:]}"
    # the target is ~90 s on the project machine; twice that means something got much slower
    assert res.elapsed < budget, f"{path.name} took {res.elapsed:.0f} s"


SMALL = {
    "cells": [
        {"cell_type": "markdown", "id": "t0", "metadata": {}, "source": ["# a small notebook"]},
        {"cell_type": "code", "id": "t1", "metadata": {}, "execution_count": None, "outputs": [],
         "source": ["import sys, warnings\n", "import matplotlib.pyplot as plt\n", "x = 21\n",
                    "print('x is', x)\n", "print('careful', file=sys.stderr)\n", "x * 2"]},
        {"cell_type": "code", "id": "t2", "metadata": {}, "execution_count": None, "outputs": [],
         "source": ["fig, ax = plt.subplots()\n", "ax.plot([0, 1], [0, 1])\n", "plt.show()\n",
                    "print('after')\n", "plt.figure()\n", "plt.plot([1, 0])"]},
        {"cell_type": "code", "id": "t3", "metadata": {}, "execution_count": None, "outputs": [],
         "source": ["import pandas as pd\n", "pd.DataFrame({'a': [1, 2]})"]},
    ],
    "metadata": {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"}},
    "nbformat": 4,
    "nbformat_minor": 5,
}


def test_store_records_what_jupyter_shows_and_clear_removes_it(tmp_path):
    runner = _runner()
    path = tmp_path / "small.ipynb"
    path.write_text(json.dumps(SMALL, indent=1) + "\n", encoding="utf-8")
    res = runner.execute_cells(path, tmp_path / "work", timeout=300)
    assert res.returncode == 0, res.stderr
    runner.store(path, res.outputs)
    nb = _load(path)
    check_outputs(nb["cells"], path.name)
    first, second, third = (c for c in nb["cells"] if c["cell_type"] == "code")
    assert [o["output_type"] for o in first["outputs"]] == ["stream", "stream", "execute_result"]
    assert _text(first["outputs"][0]["text"]) == "x is 21\n" and first["outputs"][1]["name"] == "stderr"
    assert _text(first["outputs"][2]["data"]["text/plain"]) == "42"
    # plt.show() draws the first figure where it is called; the figure left open comes after the value
    kinds = [o["output_type"] for o in second["outputs"]]
    assert kinds == ["display_data", "stream", "execute_result", "display_data"], kinds
    png = second["outputs"][0]["data"]["image/png"]
    assert base64.b64decode(png)[:8] == b"\x89PNG\r\n\x1a\n"
    assert "<table" in _text(third["outputs"][0]["data"]["text/html"])
    assert [c["execution_count"] for c in (first, second, third)] == [1, 2, 3]
    assert runner.clear(path) and not runner.clear(path)
    assert _load(path) == SMALL


def test_a_failing_cell_is_reported_and_nothing_is_stored(tmp_path):
    runner = _runner()
    nb = json.loads(json.dumps(SMALL))
    nb["cells"][2]["source"] = ["raise RuntimeError('boom')"]
    path = tmp_path / "bad.ipynb"
    path.write_text(json.dumps(nb), encoding="utf-8")
    res = runner.execute_cells(path, tmp_path / "work", timeout=300)
    assert res.returncode == 1 and "RuntimeError: boom" in res.stderr
    assert len(res.outputs) == 2 and res.outputs[-1][-1]["output_type"] == "error"
    assert res.outputs[-1][-1]["ename"] == "RuntimeError"


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, ended but not yet reaped, does not)."""
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.is_file() and stat.read_text().rsplit(")", 1)[1].split()[0] == "Z")


def test_a_timeout_ends_the_notebook_and_its_subprocesses(tmp_path):
    import time

    runner = _runner()
    nb = json.loads(json.dumps(SMALL))
    nb["cells"][2]["source"] = ["import subprocess, sys, time\n",
                                "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)'])\n",
                                "open('child.pid', 'w').write(str(child.pid))\n",
                                "time.sleep(120)"]
    path = tmp_path / "slow.ipynb"
    path.write_text(json.dumps(nb), encoding="utf-8")
    work = tmp_path / "work"
    t0 = time.perf_counter()
    res = runner.execute_cells(path, work, timeout=5)
    assert res.returncode == 124 and "timed out after 5 s" in res.stderr
    assert time.perf_counter() - t0 < 60
    pid = int((work / "child.pid").read_text())
    deadline = time.perf_counter() + 10
    while _alive(pid) and time.perf_counter() < deadline:
        time.sleep(0.1)
    assert not _alive(pid), "the notebook's subprocess outlived the timeout"
