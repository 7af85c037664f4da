"""Wall time of whole ``lmpcc simulate`` and ``lmpcc sweep`` commands (one process each, imports included).

::

    python benchmarks/run_wall.py --tree . --out /tmp/wall.json              # this checkout
    python benchmarks/run_wall.py --tree /tmp/main-copy --out /tmp/before.json --repeats 2

Cases, all DLC-CA at 65 km/h with the fast path (``--solver rti``), sensor seed 0:

- ``simulate-mpcc``, ``simulate-lmpcc``: one run of the baseline MPCC / the L-MPCC+STP
  (``tests/data/closed_loop/stp``);
- ``sweep-mpcc``, ``sweep-lmpcc``: ``lmpcc sweep`` over 62, 63, 64, 65 km/h in one process (``--jobs 1``),
  so every run after the first can reuse what the first built.

``--extra ARG`` (repeatable) is appended to every command (e.g. ``--extra=--no-codegen``). Each case runs
``--repeats`` times into a fresh folder (a sweep never finds its runs cached).

Output JSON: ``tree``, ``extra`` (the appended arguments), ``cases``: per case a list of repeats with
``wall`` [s] (the whole command), ``runs`` (closed loops in it), ``per_run`` [s] (wall / runs),
``load_before`` / ``load_after`` (1-minute load average of the machine before and after), ``rc``
(the command's exit code).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STP = Path(__file__).resolve().parents[1] / "tests" / "data" / "closed_loop" / "stp"

CASES = {
    "simulate-mpcc": (["simulate", "--speed", "65", "--controller", "mpcc"], 1),
    "simulate-lmpcc": (["simulate", "--speed", "65", "--controller", "lmpcc", "--model", str(STP)], 1),
    "sweep-mpcc": (["sweep", "--speeds", "62:65:1", "--controller", "mpcc", "--jobs", "1"], 4),
    "sweep-lmpcc": (["sweep", "--speeds", "62:65:1", "--controller", "lmpcc", "--model", str(STP), "--jobs", "1"], 4),
}


def _command(case: str, out: Path, extra: list[str]) -> list[str]:
    args, _ = CASES[case]
    return [sys.executable, "-m", "lmpcc", *args, "--scenario", "dlc-ca", "--solver", "rti", "--seed", "0",
            "--out", str(out), "--no-progress", *extra]


def time_case(case: str, tree: Path, extra: list[str]) -> dict:
    """One repeat of ``case`` with ``tree`` first on PYTHONPATH."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
           "MPLBACKEND": "Agg"}
    with tempfile.TemporaryDirectory(prefix="lmpcc-wall-") as tmp:
        cmd = _command(case, Path(tmp) / "out", extra)
        load_before = os.getloadavg()[0]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            print(proc.stderr[-3000:], file=sys.stderr)
    runs = CASES[case][1]
    return {"wall": wall, "runs": runs, "per_run": wall / runs, "load_before": load_before,
            "load_after": os.getloadavg()[0], "rc": proc.returncode}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tree", type=Path, default=Path(__file__).resolve().parents[1], help="checkout to time")
    p.add_argument("--out", type=Path, required=True, help="JSON file to write")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES))
    p.add_argument("--extra", action="append", default=[], help="argument appended to every command")
    args = p.parse_args(argv)
    result = {"tree": str(args.tree.resolve()), "extra": args.extra, "cases": {}}
    for case in args.cases:
        for _ in range(args.repeats):
            rep = time_case(case, args.tree.resolve(), args.extra)
            result["cases"].setdefault(case, []).append(rep)
            print(f"{case}: {rep['wall']:.1f} s ({rep['per_run']:.1f} s/run, load {rep['load_before']:.2f}"
                  f" -> {rep['load_after']:.2f}, rc {rep['rc']})", flush=True)
            args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
