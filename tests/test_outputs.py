"""Issue 20, round 3: files, folders, disks, schedulers, commands.

One class of fault per section, each refused with a named error before any work or handled correctly:
A. no command deletes or overwrites a file it did not write (output folders are owned by their command);
B. a model folder is trusted only when its files belong together (model.json bound to model.pt);
C. Dask schedulers that are not there, not Dask, or without workers; SIGTERM while connecting;
D. two processes writing one output folder (a lock), and reruns that leave only the new run's files;
E. a full disk mid-write leaves the old folder whole (monkeypatched ``os.fsync``: every atomic writer flushes
   its temporary file with it, as a real ENOSPC often shows only there);
F. options and commands that were accepted silently, and interrupts;
G. every command with a successful end-to-end run through its CLI on small inputs.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from test_targets import known_mismatch, synthetic_log

from lmpcc import interrupt
from lmpcc.cli import main
from lmpcc.data.log import write_log

LMPCC = [sys.executable, "-m", "lmpcc"]
PAPER_RUNS = [("dlc", 55.0), ("dlc", 80.0), ("dlc-ca", 55.0), ("dlc", 60.0), ("dlc-ca", 60.0)]


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """The paper's five manoeuvres as short synthetic logs (the split of train / outlier-study works on them)."""
    root = tmp_path_factory.mktemp("logs")
    for i, (scen, v) in enumerate(PAPER_RUNS):
        log = synthetic_log(n_steps=50, speed=v / 3.6, mismatch=known_mismatch, noise=True, seed=i, scenario=scen,
                            speed_kmh=v)
        write_log(root / f"{scen}_{v:g}.parquet", log.frame, log.metadata)
    return root


def _train(log: Path, out: Path, *extra: str) -> None:
    assert main(["train", "--logs", str(log), "--model", "gp", "--n-dict", "15", "--max-iter", "3", "--no-progress",
                 "--out", str(out), *extra]) == 0


@pytest.fixture(scope="module")
def models(logs, tmp_path_factory):
    """Two models with the same settings on different logs (same file sizes, different content)."""
    root = tmp_path_factory.mktemp("models")
    _train(logs / "dlc_55.parquet", root / "a")
    _train(logs / "dlc_80.parquet", root / "b")
    return root / "a", root / "b"


def _err(capsys) -> str:
    return capsys.readouterr().err


def _snapshot(d: Path) -> dict[str, bytes]:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _user_folder(d: Path) -> dict[str, bytes]:
    d.mkdir(parents=True, exist_ok=True)
    (d / "model.json").write_text('{"name": "app"}')  # a file merely called model.json
    (d / "summary.json").write_text('{"mine": true}')
    (d / "notes.txt").write_text("mine")
    return _snapshot(d)


# ---- A. output folders are owned by their command ---------------------------------------------------------
def _argv(command: str, logs: Path, model: Path, out: Path, tmp_path: Path) -> list[str]:
    csv = tmp_path / "drive.csv"
    return {
        "simulate": ["simulate", "--speed", "40", "--controller", "pursuit", "--t-max", "1", "--no-progress"],
        "train": ["train", "--logs", str(logs / "dlc_55.parquet"), "--model", "gp", "--n-dict", "10", "--max-iter",
                  "2", "--no-progress"],
        "import-log": ["import-log", str(csv), "--columns", str(tmp_path / "map.toml")],
        "evaluate-models": ["evaluate-models", "--model", str(model), "--logs", str(logs / "dlc_60.parquet"),
                            "--no-figures"],
        "sweep": ["sweep", "--controller", "pursuit", "--speeds", "40", "--t-max", "1", "--jobs", "1", "--no-progress"],
        "collect": ["collect", "--runs", "dlc:40", "--controller", "pursuit", "--jobs", "1", "--no-progress"],
        "outlier-study": ["outlier-study", "--logs", str(logs), "--rates", "0", "--models", "gp", "--n-dict", "10",
                          "--max-iter", "2"],
        "compare-models": ["compare-models", "--speed", "40", "--ay-step", "0.4", "--hold-time", "1", "--no-progress"],
        "reproduce": ["reproduce", "--quick", "--jobs", "1", "--no-progress"],
    }[command] + ["--out", str(out)]


COMMANDS = ["simulate", "train", "import-log", "evaluate-models", "sweep", "collect", "outlier-study",
            "compare-models", "reproduce"]


@pytest.mark.parametrize("command", COMMANDS)
def test_no_command_writes_into_a_users_folder(tmp_path, logs, models, capsys, command):
    """Used to: train deleted the folder (it held a model.json), the others overwrote its summary.json."""
    out = tmp_path / "mine"
    before = _user_folder(out)
    t0 = time.perf_counter()
    assert main(_argv(command, logs, models[0], out, tmp_path)) == 2
    err = _err(capsys)
    assert time.perf_counter() - t0 < 5.0  # refused before any run or fit
    assert "--out" in err and "did not write" in err and "summary.json" in err and "Traceback" not in err
    assert _snapshot(out) == before


def test_a_foreign_model_json_does_not_make_a_model_folder(tmp_path, logs, capsys):
    out = tmp_path / "app"
    before = _user_folder(out)
    (out / "data.csv").write_text("1,2\n")
    before["data.csv"] = b"1,2\n"
    assert main(_argv("train", logs, tmp_path, out, tmp_path)) == 2
    assert "it is not a model folder" in _err(capsys)
    assert _snapshot(out) == before


def test_a_model_folder_is_not_a_simulate_out(tmp_path, models, capsys):
    """Used to overwrite the model's training summary.json with the run's."""
    d = tmp_path / "model"
    shutil.copytree(models[0], d)
    before = _snapshot(d)
    assert main(["simulate", "--speed", "40", "--controller", "pursuit", "--t-max", "1", "--out", str(d)]) == 2
    err = _err(capsys)
    assert "it is not a run folder" in err and "lmpcc train's" in err
    assert _snapshot(d) == before
    # the library call refuses it as well, and a cache folder (spec.json, result.json) is no run folder either
    from lmpcc.output_folder import ForeignFilesError
    from lmpcc.simulation import SimulationSpec, simulate

    with pytest.raises(ForeignFilesError):
        simulate(SimulationSpec(controller="pursuit", speed_kmh=40, t_max=0.2), d, progress=False)


def test_the_current_folder_is_never_replaced(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "--speed", "40", "--controller", "pursuit", "--t-max", "1", "--out", "."]) == 2
    assert "the current folder" in _err(capsys)


def test_the_run_cache_keeps_a_folder_it_did_not_write(tmp_path):
    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.cache import RunCache, TaskOutput

    cache = RunCache(tmp_path)
    spec = SimulationSpec(controller="pursuit")
    folder = cache.folder(spec)
    folder.mkdir(parents=True)
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not written here"):
        cache.put(spec, TaskOutput({"ok": True}))
    assert (folder / "notes.txt").read_text() == "mine"


# ---- B. model folders: model.json bound to model.pt -------------------------------------------------------
def _edited(models, tmp_path, edit) -> Path:
    d = tmp_path / "model"
    shutil.copytree(models[0], d)
    meta = json.loads((d / "model.json").read_text())
    edit(meta)
    (d / "model.json").write_text(json.dumps(meta))
    return d


def _permute(m):
    m["features"]["names"] = m["features"]["names"][::-1]


EDITS = [
    (lambda m: m["spec"].update(model="stp"), "spec.model = 'stp' differs from what model.pt was saved with ('gp')"),
    (lambda m: m["spec"].update(kernel="rbf"), "spec.kernel = 'rbf' differs"),
    (lambda m: m["params"].update(mass=1800.0), "params.mass = 1800.0 differs"),
    (_permute, "features.names[0] = "),
    (lambda m: m["target_options"].update(input_profile="hold"), "target_options.input_profile = 'hold' differs"),
    (lambda m: m["channels"]["dr"].update(rows=m["channels"]["dr"]["rows"][::-1]), "channels.dr.rows[0] = "),
    (lambda m: m["digests"].pop("train.parquet"), "key 'digests' lists"),
]


@pytest.mark.parametrize("edit, message", EDITS, ids=["model", "kernel", "mass", "features", "target_options",
                                                      "rows", "digests"])
def test_an_edited_model_json_is_refused_naming_the_key(tmp_path, models, logs, capsys, edit, message):
    from lmpcc.learn import MismatchModel
    from lmpcc.models.persistence import ModelFileError

    d = _edited(models, tmp_path, edit)
    with pytest.raises(ModelFileError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        MismatchModel.load(d)
    assert main(["evaluate-models", "--model", str(d), "--logs", str(logs / "dlc_60.parquet"), "--no-figures",
                 "--out", str(tmp_path / "e")]) == 2
    err = _err(capsys)
    assert "model.json was edited" in err and err.count("\n") == 1


@pytest.mark.parametrize("name", ["model.pt", "train.parquet", "dr.posterior.json"])
def test_another_models_file_is_refused_naming_it(tmp_path, models, name):
    from lmpcc.learn import MismatchModel
    from lmpcc.models.persistence import ModelFileError

    d = tmp_path / "model"
    shutil.copytree(models[0], d)
    shutil.copy(models[1] / name, d / name)
    with pytest.raises(ModelFileError, match=f"{name}' is not the file this model was saved with"):
        MismatchModel.load(d)


def _fifo(p: Path) -> None:
    p.unlink()
    os.mkfifo(p)


def _dev_zero(p: Path) -> None:
    p.unlink()
    p.symlink_to("/dev/zero")


def _folder(p: Path) -> None:
    p.unlink()
    p.mkdir()


@pytest.mark.parametrize("name", ["model.pt", "model.json", "train.parquet"])
@pytest.mark.parametrize("make, kind", [(_fifo, "a FIFO"), (_dev_zero, "a character device"), (_folder, "a folder")],
                         ids=["fifo", "dev-zero", "folder"])
def test_a_model_file_that_is_not_a_regular_file_says_what_it_is(tmp_path, models, capsys, name, make, kind):
    """A FIFO or a link to /dev/zero read "does not exist" (model.pt) or blocked for ever (model.json)."""
    from lmpcc.learn import MismatchModel
    from lmpcc.models.persistence import ModelFileError

    d = tmp_path / "model"
    shutil.copytree(models[0], d)
    make(d / name)
    with pytest.raises(ModelFileError, match=f"{name}'? is not a regular file: it is {kind}"):
        MismatchModel.load(d)


@pytest.mark.parametrize("make, kind", [(_fifo, "a FIFO"), (_dev_zero, "a character device")], ids=["fifo", "dev-zero"])
def test_persistence_names_a_model_file_that_is_not_a_regular_file(tmp_path, models, make, kind):
    from lmpcc.models.persistence import CorruptModelFileError, load

    path = tmp_path / "model.pt"
    shutil.copy(models[0] / "model.pt", path)
    make(path)
    with pytest.raises(CorruptModelFileError, match=f"model.pt is not a regular file: it is {kind}"):
        load(path)


def test_a_pickle_of_other_objects_is_one_line(tmp_path, models, logs, capsys):
    import fractions

    import torch

    d = tmp_path / "model"
    shutil.copytree(models[0], d)
    torch.save({"a": fractions.Fraction(1, 3)}, d / "model.pt")
    assert main(["evaluate-models", "--model", str(d), "--logs", str(logs / "dlc_60.parquet"), "--no-figures",
                 "--out", str(tmp_path / "e")]) == 2
    err = _err(capsys)
    assert err.count("\n") == 1 and "holds Python objects other than plain data" in err
    assert "fractions.Fraction" in err and "weights_only" not in err and "\x1b" not in err


def test_a_version_1_model_folder_still_loads_with_the_checks_model_pt_allows(tmp_path, models):
    from lmpcc.learn import MismatchModel
    from lmpcc.models.persistence import ModelFileError

    def v1(m):
        m["version"] = 1
        del m["digests"]

    d = _edited(models, tmp_path, v1)
    assert MismatchModel.load(d).channels == ("dfy_front", "dfy_rear", "dr")
    meta = json.loads((d / "model.json").read_text())
    meta["spec"]["model"] = "stp"
    (d / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="spec.model = 'stp' but model.pt holds a ExactGP"):
        MismatchModel.load(d)


# ---- C. schedulers ------------------------------------------------------------------------------------------
class _Server:
    """A local TCP port (127.0.0.1 only) that accepts and then never answers, or answers ``reply``."""

    def __init__(self, reply: bytes = b"") -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.accepted = threading.Event()
        self.conns: list[socket.socket] = []
        self.reply = reply
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(conn)
            if self.reply:
                conn.sendall(self.reply)
            self.accepted.set()

    def close(self) -> None:
        for c in self.conns:
            c.close()
        self.sock.close()


@pytest.mark.parametrize("reply, message", [(b"", "no Dask handshake within 2 s"),
                                            (b"\xff" * 64, "--scheduler = ")], ids=["silent", "garbage"])
def test_a_port_that_is_not_dask_is_a_named_error_in_bounded_time(reply, message):
    """Used to hang > 300 s (silent), or to end in a traceback (a peer answering garbage: a 3 EiB allocation)."""
    pytest.importorskip("distributed")
    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.tasks import simulate_task
    from lmpcc.study.runner import Runner, SchedulerError

    server = _Server(reply)
    try:
        t0 = time.monotonic()
        with pytest.raises(SchedulerError, match=message) as err:
            with Runner(None, scheduler=server.address, connect_timeout=2) as runner:
                runner.run([SimulationSpec(controller="pursuit", t_max=0.5)], simulate_task)
        assert time.monotonic() - t0 < 15
        assert server.address in str(err.value)
    finally:
        server.close()


def test_sigterm_while_connecting_stops_at_once(tmp_path):
    """Used to be swallowed: the sweep went on waiting for the silent port."""
    pytest.importorskip("distributed")
    server = _Server()
    out = tmp_path / "s"
    try:
        proc = subprocess.Popen(LMPCC + ["sweep", "--controller", "pursuit", "--speeds", "40", "--t-max", "1",
                                         "--scheduler", server.address, "--no-progress", "--out", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        try:
            assert server.accepted.wait(60), "the sweep never connected"
            time.sleep(0.5)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            stdout, stderr = proc.communicate(timeout=20)
            took = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    finally:
        server.close()
    assert proc.returncode == 143 and took < 5, (proc.returncode, took, stderr[-500:])
    assert "Traceback" not in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["interrupted"] == "SIGTERM"


@pytest.fixture
def no_worker_scheduler():
    """An in-process Dask scheduler without workers."""
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=0, processes=False, dashboard_address=None,
                                       scheduler_kwargs={"dashboard": False, "dashboard_address": ":0"})
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def test_a_scheduler_without_workers_is_refused_not_reported_complete(tmp_path, monkeypatch, capsys,
                                                                        no_worker_scheduler):
    """Used to end in complete: true with the first speed as the first failure: a run that never ran."""
    from lmpcc.study.runner import Runner

    monkeypatch.setitem(Runner.__init__.__kwdefaults__, "worker_timeout", 1.0)
    out = tmp_path / "s"
    t0 = time.monotonic()
    assert main(["sweep", "--controller", "pursuit", "--speeds", "40", "--t-max", "1", "--scheduler",
                 no_worker_scheduler, "--no-progress", "--out", str(out)]) == 2
    assert time.monotonic() - t0 < 20
    err = _err(capsys)
    assert "no Dask worker joined within 1 s" in err and "dask worker" in err
    assert not (out / "summary.json").exists()


class _LostCluster:
    """A client whose cluster has lost every worker: nothing ever finishes."""

    class Future:
        status = "pending"

        def done(self) -> bool:
            return False

    def submit(self, *args, **kwargs):
        return self.Future()

    def nthreads(self):
        return {}

    def cancel(self, futures, force=False):
        pass

    def close(self, timeout=None):
        pass


def test_runs_of_a_cluster_that_lost_its_workers_are_not_run_not_failed(tmp_path):
    from lmpcc.simulation import SimulationSpec
    from lmpcc.study.cache import TaskOutput
    from lmpcc.study.runner import Runner
    from lmpcc.study.sweep import run_sweep

    runner_init = Runner.__init__

    def init(self, *args, **kwargs):
        runner_init(self, *args, **{**kwargs, "worker_timeout": 0.5})
        self._client = _LostCluster()

    import unittest.mock

    with unittest.mock.patch.object(Runner, "__init__", init):
        summary = run_sweep(SimulationSpec(controller="pursuit"), [40, 50], bisect=True, scheduler="tcp://127.0.0.1:1",
                            out=tmp_path, progress=False, task=lambda s: TaskOutput({}))
    assert summary["complete"] is False and summary["interrupted"] is None
    assert "every Dask worker" in summary["stopped"]
    assert summary["results"][0]["first_fail_kmh"] is None  # no failure made up from runs that never ran
    assert [m["state"] for m in summary["runs_incomplete"]] == ["not_run", "not_run"]


# ---- D. shared output folders ---------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["simulate", "train", "sweep", "evaluate-models"])
def test_a_folder_another_process_writes_is_refused_naming_it(tmp_path, logs, models, capsys, command):
    from lmpcc.output_folder import OutputFolder

    out = tmp_path / "busy"
    other = "sweep" if command == "sweep" else command
    with OutputFolder(out, other, whole=command != "sweep"):
        assert main(_argv(command, logs, models[0], out, tmp_path)) == 2
    err = _err(capsys)
    assert f"is in use by lmpcc {other} (pid {os.getpid()}" in err
    assert not out.exists()  # nothing written; the holder created the folder and removed it (and its lock) again


def test_two_concurrent_simulate_runs_into_one_folder(tmp_path):
    """Used to: both printed "wrote" and the last writer won."""
    out = tmp_path / "run"
    argv = LMPCC + ["simulate", "--speed", "40", "--controller", "pursuit", "--t-max", "12", "--no-progress",
                    "--out", str(out)]
    procs = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    res = [(p, *p.communicate(timeout=300)) for p in procs]
    codes = sorted(p.returncode for p, _, _ in res)
    assert codes == [0, 2], [e[-300:] for _, _, e in res]
    assert sum("wrote" in o for _, o, _ in res) == 1
    (refused,) = [e for p, _, e in res if p.returncode == 2]
    assert "is in use by lmpcc simulate (pid" in refused and "Traceback" not in refused
    assert sorted(p.name for p in out.iterdir()) == ["log.parquet", "run.png", "summary.json"]


def test_a_rerun_leaves_only_the_new_runs_files(tmp_path):
    """A pursuit run into an MPCC run's folder used to leave the MPCC's controller.arrow beside it."""
    from lmpcc.simulation import SimulationSpec, simulate

    out = tmp_path / "run"
    simulate(SimulationSpec(controller="pursuit", speed_kmh=40, t_max=0.3), out, progress=False, figure=False)
    summary = json.loads((out / "summary.json").read_text())
    (out / "controller.arrow").write_bytes(b"an older run's diagnostics")  # as an MPCC run leaves it
    summary["files"]["controller_log"] = "controller.arrow"
    (out / "summary.json").write_text(json.dumps(summary))
    (out / ".log.parquet.abcd1234.tmp.parquet").write_bytes(b"a killed write's leftover")
    simulate(SimulationSpec(controller="pursuit", speed_kmh=40, t_max=0.3, seed=2), out, progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["log.parquet", "run.png", "summary.json"]
    assert json.loads((out / "summary.json").read_text())["seed"] == 2
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left beside


# ---- E. a full disk -------------------------------------------------------------------------------------
def _full_disk_at(monkeypatch, n: int) -> dict[str, int]:
    """The ``n``-th flush of a file to disk fails with ENOSPC (every atomic writer of lmpcc.io flushes)."""
    real, calls = os.fsync, {"n": 0}

    def fsync(fd):
        calls["n"] += 1
        if calls["n"] == n:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return calls


FULL_DISK = [  # (command, flushes before the failing one)
    ("simulate", 1),  # log.parquet written, run.png fails
    ("train", 3),  # train.parquet and two posteriors written, the third fails
    ("import-log", 1),  # log.parquet written, summary.json fails
    ("evaluate-models", 0),
    ("outlier-study", 1),  # the figure written, summary.json fails
    ("compare-models", 1),
    ("sweep", 1),  # summary.json staged, table.txt fails: neither may change
]


@pytest.mark.parametrize("command, before", FULL_DISK, ids=[c for c, _ in FULL_DISK])
def test_a_full_disk_leaves_the_old_folder_whole(tmp_path, logs, models, monkeypatch, capsys, command, before):
    """Used to end in a traceback, leaving a new log.parquet beside the old run's summary.json and run.png."""
    if command == "import-log":
        _vehicle_csv(tmp_path)
    out = tmp_path / "out"
    argv = _argv(command, logs, models[0], out, tmp_path)
    assert main(argv) == 0
    old = _snapshot(out)
    again = argv[:-2] + (["--seed", "1"] if command in ("simulate", "train") else []) + \
        (["--speed", "55"] if command == "import-log" else []) + argv[-2:]
    _full_disk_at(monkeypatch, before + 1)
    assert main(again) == 1
    err = _err(capsys)
    assert "disk is full" in err and "nothing was replaced" in err and "Traceback" not in err
    assert _snapshot(out) == old
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left


def _vehicle_csv(tmp_path: Path) -> None:
    from test_import_log import COLUMNS, UNITS, vehicle_csv

    vehicle_csv(tmp_path / "drive.csv", n_steps=120)
    (tmp_path / "map.toml").write_text("[columns]\n" + "".join(f'{k} = "{v}"\n' for k, v in COLUMNS.items())
                                       + "[units]\n" + "".join(f'{k} = "{v}"\n' for k, v in UNITS.items()))


def test_a_model_file_is_written_whole_on_a_full_disk(tmp_path, models, monkeypatch):
    """torch's zip writer reports a full disk as 'unexpected pos 576 vs 534': the bytes are written by lmpcc."""
    from lmpcc.io import DiskFullError
    from lmpcc.models.persistence import load, save

    model = load(models[0] / "model.pt")
    path = tmp_path / "m.pt"
    _full_disk_at(monkeypatch, 1)
    with pytest.raises(DiskFullError, match="nothing was replaced"):
        save(model, path)
    assert not list(tmp_path.iterdir())


# ---- F. options and commands ------------------------------------------------------------------------------
def test_evaluate_models_refuses_logs_of_another_vehicle(tmp_path, models, logs, capsys):
    from lmpcc import config
    from lmpcc.data.log import read_log
    from lmpcc.vehicle.params import VehicleParams

    log = read_log(logs / "dlc_60.parquet")
    other = config.replace(VehicleParams(), mass=1800.0)
    path = write_log(tmp_path / "bmw.parquet", log.frame, {**log.metadata, "vehicle_params": config.to_dict(other)})
    assert main(["evaluate-models", "--model", str(models[0]), "--logs", str(path), "--no-figures", "--out",
                 str(tmp_path / "e")]) == 2
    err = _err(capsys)
    assert "records another vehicle than the model: params.mass = 1800.0 in the log" in err
    assert not (tmp_path / "e").exists()


def _stand_in(spec):
    from lmpcc.study.cache import TaskOutput

    return TaskOutput({"status": "completed", "passed": True, "reason": "", "state_estimate": None,
                       "metrics": {"n_steps": 1}, "time_budget_ms": spec.time_budget_ms})


def test_collect_passes_the_time_budget_to_its_runs(tmp_path, monkeypatch):
    from lmpcc.study import tasks

    monkeypatch.setattr(tasks, "simulate_task", _stand_in)
    assert main(["collect", "--runs", "dlc:40", "--solver", "rti", "--time-budget", "30", "--jobs", "1",
                 "--no-progress", "--out", str(tmp_path)]) == 0
    (result,) = tmp_path.glob("*/result.json")
    assert json.loads(result.read_text())["time_budget_ms"] == 30.0


def _stop_at_once(spec):
    interrupt.request(signal.SIGINT)
    return _stand_in(spec)


def test_an_interrupted_collect_does_not_claim_its_runs(tmp_path, monkeypatch, capsys):
    """Used to print "wrote ... (3 runs)" when none had completed."""
    from lmpcc.study import tasks

    monkeypatch.setattr(tasks, "simulate_task", _stop_at_once)
    assert main(["collect", "--runs", "dlc:40", "dlc:45", "dlc:50", "--jobs", "1", "--no-progress", "--out",
                 str(tmp_path)]) == 130
    out = capsys.readouterr()
    assert "(3 runs)" not in out.out and "INCOMPLETE: 0 of 3 runs complete" in out.err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["complete"] is False and summary["n_complete"] == 0 and summary["stopped"] == "SIGINT"
    interrupt.clear()


@pytest.mark.parametrize("extra, message", [
    (["--jobs", "0"], "--jobs = 0 is invalid"),
    (["--jobs", "-1"], "--jobs = -1 is invalid"),
    (["--redo", "nosuchstage"], "--redo 'nosuchstage' is invalid: allowed collect, train-gp"),
    (["--redo", "train-gp", "--models", "."], "with --models the models are imported"),
], ids=["jobs-0", "jobs-negative", "redo-unknown", "redo-train-with-models"])
def test_reproduce_refuses_bad_options_before_any_stage(tmp_path, capsys, extra, message):
    t0 = time.perf_counter()
    assert main(["reproduce", "--quick", "--no-progress", "--out", str(tmp_path / "s"), *extra]) == 2
    assert message in _err(capsys) and time.perf_counter() - t0 < 5
    assert not (tmp_path / "s" / "stages").exists()


def _default_sigint() -> None:
    # A child inherits an ignored SIGINT (POSIX), and Python then leaves it ignored, as a background job of a
    # non-interactive shell is meant to: these tests are about a terminal's Ctrl-C, whatever the test
    # process's own disposition is.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen(LMPCC + argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True,
                            preexec_fn=_default_sigint)


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_train_stops_cleanly_on_a_signal_and_keeps_the_old_model(tmp_path, logs, models, sig, code):
    """Ctrl-C used to end in a traceback."""
    out = tmp_path / "model"
    shutil.copytree(models[0], out)
    old = _snapshot(out)
    proc = _start(["train", "--logs", str(logs), "--model", "stp", "--n-dict", "200", "--max-iter", "5000",
                   "--restarts", "20", "--no-progress", "--out", str(out)])
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # "lmpcc train: stp (matern52) on N rows ...": the fit runs
        assert "lmpcc train: stp" in line, line
        time.sleep(1.0)
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == code, stderr[-600:]
    assert "Traceback" not in stderr and f"stopped by {signal.Signals(sig).name}; no output was left" in stderr
    assert _snapshot(out) == old
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_a_log_that_is_a_fifo_is_named_not_read(tmp_path, capsys):
    """Used to block for good (and, with SIGTERM raised as an exception, to ignore SIGTERM while blocked)."""
    fifo = tmp_path / "drive.parquet"
    os.mkfifo(fifo)
    t0 = time.perf_counter()
    assert main(["train", "--logs", str(fifo), "--out", str(tmp_path / "m")]) == 2
    assert "is not a regular file: it is a FIFO" in _err(capsys) and time.perf_counter() - t0 < 5


BLOCKED = """
import sys
import pyarrow.parquet as pq
from lmpcc import interrupt
with interrupt.raise_on_signals(grace=1.0):
    print("blocking", flush=True)
    pq.read_schema(sys.argv[1])  # a FIFO nobody writes: pyarrow retries the interrupted open in C
"""


def test_sigterm_is_obeyed_while_blocked_in_a_native_call(tmp_path):
    """A Python-level handler cannot run while a native call blocks: the watchdog ends the process."""
    fifo = tmp_path / "x.parquet"
    os.mkfifo(fifo)
    proc = subprocess.Popen([sys.executable, "-c", BLOCKED, str(fifo)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        assert proc.stdout.readline().strip() == "blocking"
        time.sleep(0.5)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 143 and took < 5, (proc.returncode, took, err)
    assert "SIGTERM not handled within 1 s (blocked in a native call)" in err


# ---- G. every command end to end through its CLI -----------------------------------------------------------
def test_outlier_study_end_to_end(tmp_path, logs, capsys):
    out = tmp_path / "o"
    assert main(["outlier-study", "--logs", str(logs), "--rates", "0,20", "--models", "gp", "stp", "--n-dict", "15",
                 "--max-iter", "3", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["command"] == "outlier-study" and s["rates"] == [0.0, 0.2] and s["models"] == ["gp", "stp"]
    assert len(s["results"]) == 4 and set(s["rise"]) == {"gp", "stp"}
    assert set(s["results"][0]["channels"]) == {"dfy_front", "dfy_rear", "dr"}
    assert (out / "outliers.png").stat().st_size > 10_000
    assert sorted(p.name for p in out.iterdir()) == ["outliers.png", "summary.json"]
    assert "rise gp" in capsys.readouterr().out


def test_compare_models_end_to_end(tmp_path, capsys):
    out = tmp_path / "c"
    assert main(["compare-models", "--speed", "40", "--ay-step", "0.4", "--hold-time", "1", "--no-progress",
                 "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["command"] == "compare-models" and s["speed_kmh"] == pytest.approx(40.0)
    res = s["plants"]["highfidelity"]
    assert res["steady_state"] and res["step_steer"]["failure"] is None
    assert (out / "compare_models.png").stat().st_size > 10_000
    assert "step steer" in capsys.readouterr().out


def test_reproduce_end_to_end_smoke_study(tmp_path, capsys):
    """The whole study on the smallest settings (one speed, 1 s runs, 20-point models, the fast path for the
    logs too): about 50 s of CPU (80 s on a shared two-core machine); the rerun is taken from the cache."""
    out = tmp_path / "study"
    argv = ["reproduce", "--quick", "--seeds", "0", "--collect-solver", "rti", "--speeds", "65", "--t-max", "1",
            "--n-dict", "20", "--max-iter", "5", "--jobs", "1", "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    for name in ("fig1.png", "mismatch.png", "limits.png", "results.md", "results.csv", "report.md", "summary.json"):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    assert s["command"] == "reproduce" and s["complete"] and len(s["claims"]) == 6
    assert s["settings"]["t_max"] == 1.0
    # the study's models carry the calibrated variance, its sensor share from the collected logs
    for kind, ev in s["evaluation"].items():
        for c, m in ev.items():
            assert m["coverage_2sigma_true_calibrated"] is not None, (kind, c)
    # --quick: the oracle not run; the ablations at the critical speed (every 1 s run fails: 65 km/h)
    assert {r["controller"] for r in s["closed_loop"] if r["available"]} == {
        "mpcc", "lmpcc-gp", "lmpcc-stp", "lmpcc-gp-mean", "lmpcc-gp-var", "lmpcc-stp-mean", "lmpcc-stp-var"}
    assert [r["status"] for r in s["closed_loop"] if r["controller"] == "oracle"] == [
        "not run: this study leaves the bound out"]
    assert "lmpcc reproduce: wrote" in capsys.readouterr().out
    t0 = time.perf_counter()
    assert main(argv) == 0
    again = json.loads((out / "summary.json").read_text())
    assert all(st["state"] == "cached" for st in again["stages"].values()) and time.perf_counter() - t0 < 30


FAULTS = {
    "A output folders owned": len(COMMANDS) + 4,
    "B model folders bound": len(EDITS) + 3 + 9 + 2 + 1 + 1,
    "C schedulers": 2 + 1 + 1 + 1,
    "D shared folders": 4 + 1 + 1,
    "E full disk": len(FULL_DISK) + 1,
    "F options and commands": 1 + 1 + 1 + 4 + 2 + 2,
    "G end to end": 3,
}
"""Faults tried here per class (the tally of issue 20, round 3)."""
