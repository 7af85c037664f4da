"""A sweep on a real Dask cluster (a ``dask scheduler`` and two ``dask worker`` processes started here)
gives the embedded default's table, also when one worker is killed mid-sweep."""

from __future__ import annotations

import glob
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from lmpcc.simulation import SimulationSpec  # noqa: E402

SWEEP = dict(base=SimulationSpec(controller="pursuit", t_max=4.0), speeds=[40, 80, 120], seeds=[0, 1])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + 10
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


@pytest.fixture
def dask_cluster(tmp_path):
    """``tcp://127.0.0.1:PORT`` of a scheduler with two single-threaded workers (no nanny), and the workers."""
    from distributed import Client

    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    log = open(tmp_path / "dask.log", "w")
    kw = dict(env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True, cwd=tmp_path)
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port",
                               str(port), "--no-dashboard"], **kw)]
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline or procs[0].poll() is not None:
                    raise RuntimeError("dask scheduler did not start: " + (tmp_path / "dask.log").read_text())
                time.sleep(0.2)
        workers = [
            subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--nthreads", "1", "--no-nanny",
                              "--no-dashboard", "--name", f"w{i}"], **kw)
            for i in range(2)
        ]
        procs += workers
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=90)
        yield address, workers
    finally:
        _stop(procs)
        log.close()


def _runs(summary: dict) -> list[tuple]:
    return [(r["seed"], run["speed_kmh"], run["status"], run["passed"], run["x_first"])
            for r in summary["results"] for run in r["runs"]]


def test_dask_cluster_sweep_matches_embedded_and_survives_a_lost_worker(tmp_path, dask_cluster):
    from lmpcc.study.sweep import format_table, run_sweep

    address, workers = dask_cluster
    embedded = run_sweep(**SWEEP, jobs=2, out=tmp_path / "embedded", progress=False)

    out = tmp_path / "dask"
    killed: dict[str, int] = {}

    def kill_one_worker_after_the_first_result() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            n = len(glob.glob(str(out / "**" / "result.json"), recursive=True))
            if n:
                killed["results_before"] = n
                os.killpg(workers[0].pid, signal.SIGKILL)
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_worker_after_the_first_result, daemon=True)
    killer.start()
    notes: list[str] = []
    dist = run_sweep(**SWEEP, scheduler=address, out=out, progress=False, log=notes.append)
    killer.join(timeout=5)
    assert workers[0].wait(timeout=10) == -signal.SIGKILL
    assert killed["results_before"] < 6  # the worker died mid-sweep
    assert dist["complete"] and dist["runs_done"] == 6 and dist["runs_error"] == 0
    assert format_table(dist) == format_table(embedded)
    assert _runs(dist) == _runs(embedded)
    assert any("2 worker(s)" in n for n in notes)
    # results were written by the client: every run folder is complete under --out
    assert len(glob.glob(str(out / "**" / "log.parquet"), recursive=True)) == 6
    assert (Path(out) / "summary.json").exists()


def test_unreachable_scheduler_is_a_named_error():
    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.tasks import simulate_task
    from lmpcc.study.runner import Runner, SchedulerError

    address = f"tcp://127.0.0.1:{_free_port()}"
    with pytest.raises(SchedulerError, match="cannot connect") as err:
        with Runner(None, scheduler=address, connect_timeout=2) as runner:
            runner.run([SimulationSpec(controller="pursuit", t_max=1.0)], simulate_task)
    assert address in str(err.value) and isinstance(err.value, ValueError)  # the CLI's one-line error, exit 2


def test_a_cluster_without_workers_is_refused_before_any_run(tmp_path):
    """Used to wait 120 s, fail the runs as 'error' and report complete: true with the first speed as the first
    failure: a run that never ran. Now a named error after the wait for a first worker, and no run."""
    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.tasks import simulate_task
    from lmpcc.study.runner import Runner, SchedulerError

    port = _free_port()
    log = open(tmp_path / "dask.log", "w")
    sched = subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--no-dashboard"], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        notes: list[str] = []
        t0 = time.monotonic()
        with pytest.raises(SchedulerError, match="no Dask worker joined within 2 s"):
            with Runner(None, scheduler=f"tcp://127.0.0.1:{port}", connect_timeout=60, worker_timeout=2,
                        log=notes.append) as runner:
                runner.run([SimulationSpec(controller="pursuit", t_max=1.0)], simulate_task)
        assert time.monotonic() - t0 < 60
        assert any("has no worker yet: waiting up to 2 s" in n for n in notes)
    finally:
        _stop([sched])
        log.close()
