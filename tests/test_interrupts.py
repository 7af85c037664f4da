"""SIGINT / SIGTERM stop a run within one controller step and a sweep promptly, keeping what was done."""

from __future__ import annotations

import glob
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from lmpcc import interrupt

LMPCC = [sys.executable, "-m", "lmpcc"]


def session_processes(sid: int) -> list[int]:
    """Processes of session ``sid`` other than its leader (the command started with start_new_session)."""
    pids = []
    for d in os.listdir("/proc"):
        if not d.isdigit() or int(d) == sid:
            continue
        try:
            fields = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            pids.append(int(d))
    return pids


def wait_gone(sid: int, timeout: float = 20.0) -> list[int]:
    t0 = time.monotonic()
    left = session_processes(sid)
    while left and time.monotonic() - t0 < timeout:
        time.sleep(0.2)
        left = session_processes(sid)
    return left


def start(args: list[str], stderr_path: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(LMPCC + args, stdout=subprocess.PIPE, stderr=open(stderr_path, "w"), text=True,
                            start_new_session=True, env=env)


def wait_for(predicate, timeout: float, proc: subprocess.Popen) -> None:
    t0 = time.monotonic()
    while not predicate():
        if proc.poll() is not None:
            raise AssertionError(f"process ended early (exit {proc.returncode})")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("timed out waiting for the process")
        time.sleep(0.1)


def kill_session(proc: subprocess.Popen) -> None:
    for pid in [proc.pid, *session_processes(proc.pid)]:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


class _StopAt:
    """A controller wrapper that asks for a stop (as a signal would) during step ``k``."""

    def __init__(self, controller, k: int) -> None:
        self.controller, self.k, self.n = controller, k, 0
        self.name = "stop-at"

    def reset(self, scenario, measurement) -> None:
        self.controller.reset(scenario, measurement)

    def solve(self, measurement, t):
        if self.n == self.k:
            interrupt.request(signal.SIGTERM)
        self.n += 1
        return self.controller.solve(measurement, t)


def test_closed_loop_stops_at_the_next_step_and_keeps_the_log():
    from lmpcc.control.closed_loop import STATUSES, run
    from lmpcc.scenarios import get_scenario
    from lmpcc.simulation import make_controller, make_plant

    plant = make_plant("highfidelity")
    scenario = get_scenario("dlc", 30 / 3.6, plant.params)
    controller = _StopAt(make_controller("pursuit", plant), k=3)
    result = run(controller, plant, scenario, progress=False)
    assert "interrupted" in STATUSES
    assert result.status == "interrupted" and not result.passed
    assert "SIGTERM" in result.reason
    assert len(result.log) == 4  # steps 0..3 logged, step 4 not started
    interrupt.clear()


def test_signal_context_nests_and_restores_handlers():
    before = signal.getsignal(signal.SIGINT)
    with interrupt.stop_on_signals():
        with interrupt.stop_on_signals():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            assert interrupt.requested() == signal.SIGINT
        assert interrupt.requested() == signal.SIGINT
    assert signal.getsignal(signal.SIGINT) is before
    assert interrupt.exit_code() == 130 and interrupt.exit_code(signal.SIGTERM) == 143
    with interrupt.stop_on_signals():
        assert interrupt.requested() is None  # a fresh outermost context starts clean
        for _ in range(3):  # Ctrl-C pressed three times in a row: still a clean stop, no exception
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.02)
        assert interrupt.requested() == signal.SIGINT
        interrupt._state["since"] -= interrupt.FORCE_AFTER + 1  # ... but a program that does not stop
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)


@pytest.mark.parametrize("solver, sig, code, times",
                         [("ipopt", signal.SIGINT, 130, 3), ("sqp", signal.SIGTERM, 143, 1)])
def test_simulate_mpcc_stops_on_a_signal_inside_the_solver(tmp_path, solver, sig, code, times):
    """IPOPT used to swallow Ctrl-C (one failed solve + fallback per interrupt, then PASSED, exit 0; the
    issue pressed Ctrl-C three times)."""
    out, err = tmp_path / "run", tmp_path / "stderr.txt"
    proc = start(["simulate", "--speed", "40", "--controller", "mpcc", "--solver", solver, "--out", str(out)], err)
    try:
        # the progress bar says when the loop runs (a few controller steps done)
        wait_for(lambda: re.search(r"\b([3-9]|\d\d+)/\d+ ", err.read_text()) is not None, 120, proc)
        for _ in range(times):
            proc.send_signal(sig)
            time.sleep(0.1)
        stdout, _ = proc.communicate(timeout=60)
    finally:
        kill_session(proc)
    assert proc.returncode == code, stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["passed"] is False
    assert signal.Signals(sig).name in summary["reason"]
    assert summary["metrics"]["n_fallbacks"] == 0  # the solve in flight was not turned into a failure
    from lmpcc.data.log import read_log

    log = read_log(out / "log.parquet")
    assert len(log.frame) >= 3 and log.metadata["status"] == "interrupted"
    assert "FAILED [interrupted" in stdout


def _sweep_args(out: Path) -> list[str]:
    return ["sweep", "--controller", "pursuit", "--speeds", "30:60:5", "--t-max", "4", "--jobs", "2",
            "--out", str(out), "--no-progress"]


def test_sweep_sigint_stops_workers_and_writes_a_partial_summary(tmp_path):
    out = tmp_path / "sweep"
    proc = start(_sweep_args(out), tmp_path / "stderr.txt")
    try:
        wait_for(lambda: glob.glob(str(out / "**" / "result.json"), recursive=True), 120, proc)
        children = session_processes(proc.pid)
        assert children, "the sweep runs in worker processes"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=60)
        stop_time = time.monotonic() - t0
        left = wait_gone(proc.pid)
    finally:
        kill_session(proc)
    assert proc.returncode == 130
    assert stop_time < 30
    assert left == []
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["interrupted"] == "SIGINT"
    done = [r["speed_kmh"] for r in summary["results"][0]["runs"]]
    missing = [m["speed_kmh"] for m in summary["runs_incomplete"]]
    assert done and missing and sorted(done + missing) == [30, 35, 40, 45, 50, 55, 60]
    assert "INCOMPLETE: stopped by SIGINT" in stdout
    # what completed is in the cache; what did not left no folder behind
    complete = glob.glob(str(out / "**" / "result.json"), recursive=True)
    assert len(complete) == len(done)


def test_sweep_parent_killed_leaves_no_process(tmp_path):
    out = tmp_path / "sweep"
    proc = start(_sweep_args(out), tmp_path / "stderr.txt")
    try:
        wait_for(lambda: glob.glob(str(out / "**" / "result.json"), recursive=True), 120, proc)
        assert session_processes(proc.pid)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        left = wait_gone(proc.pid)
    finally:
        kill_session(proc)
    assert left == []
