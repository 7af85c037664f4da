"""Refactoring guard: six closed loops whose logged commands and true states must not change by one bit.

The baseline MPCC, the L-MPCC+STP and the L-MPCC+GP on DLC-CA at 65 km/h, each with IPOPT and with RTI,
through ``lmpcc simulate`` (the command, so the test does not depend on where the library keeps its code).
The models are the committed folders in ``tests/data/closed_loop`` (sensor seed 0, paper split, the
defaults of their commit). The digests in ``closed_loop_digests.json`` were written by
``python tests/test_closed_loop_digests.py --write`` before the redesign of issue 19; a change in any
command, any true state or any step's status is a failure that names the run and the first column that
differs.

A behaviour change that is meant (a better default, a fixed bug) rewrites the file with ``--write`` in
the same commit, and the commit message says why.

The runs take the default ``codegen = "auto"``, which the suite's ``LMPCC_CODEGEN=off`` (tests/conftest.py)
turns into the interpreter: the test guards the refactoring, not the compiler. Compiled derivatives give
the same bits (``tests/test_solver_options.py`` compares compiled and interpreted closed loops).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).parent
DATA = HERE / "data" / "closed_loop"
DIGESTS = DATA / "closed_loop_digests.json"

RUNS = {
    f"{name}-{solver}": (controller, model, solver)
    for name, controller, model in (("baseline", "mpcc", None), ("lmpcc-stp", "lmpcc", "stp"), ("lmpcc-gp", "lmpcc", "gp"))
    for solver in ("ipopt", "rti")
}

COMMAND_COLUMNS = ("cmd_delta", "cmd_fx_front", "cmd_fx_rear")
STATE_PREFIX = "true_"


def run_digests(name: str, out: Path) -> dict[str, str]:
    """Run one closed loop through the CLI and return a SHA-256 per logged column (float64 bytes, or text)."""
    import numpy as np
    import pyarrow.parquet as pq

    from lmpcc.cli import main

    controller, model, solver = RUNS[name]
    argv = ["simulate", "--scenario", "dlc-ca", "--speed", "65", "--controller", controller, "--solver", solver,
            "--seed", "0", "--out", str(out), "--no-progress"]
    if model is not None:
        argv += ["--model", str(DATA / model)]
    assert main(argv) == 0, f"lmpcc {' '.join(argv)} failed"
    table = pq.read_table(out / "log.parquet")
    columns = [c for c in table.column_names if c in COMMAND_COLUMNS or c.startswith(STATE_PREFIX)] + ["status"]
    digests = {}
    for c in columns:
        values = table.column(c).to_pylist()
        if c == "status":
            raw = "\n".join(map(str, values)).encode()
        else:
            raw = np.asarray(values, dtype=np.float64).tobytes()
        digests[c] = hashlib.sha256(raw).hexdigest()
    digests["steps"] = str(table.num_rows)
    return digests


@pytest.mark.parametrize("name", sorted(RUNS))
def test_closed_loop_unchanged(name: str, tmp_path: Path) -> None:
    stored = json.loads(DIGESTS.read_text())[name]
    now = run_digests(name, tmp_path / name)
    changed = [c for c in stored if now.get(c) != stored[c]]
    assert not changed, f"{name}: the closed loop changed in {changed[:5]} (steps {stored['steps']} -> {now['steps']})"


if __name__ == "__main__":
    import os
    import tempfile

    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # as tests/conftest.py
        os.environ[var] = "1"
    os.environ.setdefault("LMPCC_CODEGEN", "off")
    import torch

    torch.set_num_threads(1)

    if "--write" not in sys.argv:
        sys.exit("usage: python tests/test_closed_loop_digests.py --write  (rewrites closed_loop_digests.json)")
    with tempfile.TemporaryDirectory() as tmp:
        result = {name: run_digests(name, Path(tmp) / name) for name in sorted(RUNS)}
    DIGESTS.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    runs = ", ".join(f"{k} ({v['steps']} steps)" for k, v in result.items())
    print(f"wrote {DIGESTS}: {runs}")
