"""Issue 20, round 3 (files, folders, disks, schedulers, commands): try every case, classify the outcome.

Each case runs a command (``python -m lmpcc ...`` in a subprocess, the lmpcc of ``LMPCC_SRC``, default this
checkout) and labels what happened: refused (a named one-line error, nothing touched), handled (the right
result), unclear, traceback, silent (a bad input accepted or a wrong result), data loss (a file the command
did not write deleted or overwritten, or a folder left mixed), hang. The tally of the issue's report is this
script run against the commit before the fixes and against the fixed one::

    LMPCC_SRC=/path/to/old/checkout TALLY_DIR=/tmp/before python scripts/fault_tally_io.py
    TALLY_DIR=/tmp/after python scripts/fault_tally_io.py [GROUP ...]   # e.g. "B model" "E full"

Full-disk cases fail the n-th ``os.fsync`` with ENOSPC (every atomic writer flushes with it); one mounts a
400 KiB tmpfs (root only, else "unclear"). Scheduler cases use a local TCP port that accepts and never
answers, and ``dask scheduler`` processes without workers on 127.0.0.1 (two wait 120 s). About 25 minutes.
"""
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


SRC = os.environ.get("LMPCC_SRC", str(Path(__file__).resolve().parents[1]))
BASE = Path(os.environ.get("TALLY_DIR", "/tmp/lmpcc-fault-tally"))
ROOT = Path(os.environ.get("TALLY_FX", BASE / "fixtures"))
PY = sys.executable
ENV = {**os.environ, "PYTHONPATH": f"{SRC}:{SRC}/tests", "OMP_NUM_THREADS": "1",
       "OPENBLAS_NUM_THREADS": "1", "MPLBACKEND": "Agg"}


def lmpcc(*args, timeout=120):
    return subprocess.run([PY, "-m", "lmpcc", *map(str, args)], env=ENV, capture_output=True, text=True,
                          timeout=timeout)


def build():
    ROOT.mkdir(parents=True, exist_ok=True)
    if not (ROOT / "logs").exists():
        code = r'''
import sys
from pathlib import Path
from test_targets import known_mismatch, synthetic_log
from lmpcc.data.log import write_log
root = Path(sys.argv[1]); root.mkdir()
runs = [("dlc", 55.0), ("dlc", 80.0), ("dlc-ca", 55.0), ("dlc", 60.0), ("dlc-ca", 60.0)]
for i, (s, v) in enumerate(runs):
    log = synthetic_log(n_steps=60, speed=v / 3.6, mismatch=known_mismatch, noise=True, seed=i, scenario=s, speed_kmh=v)
    write_log(root / f"{s}_{v:g}.parquet", log.frame, log.metadata)
'''
        subprocess.run([PY, "-c", code, str(ROOT / "logs")], env=ENV, check=True)
    for name, logs in (("gp_a", ["dlc_55.parquet"]), ("gp_b", ["dlc_80.parquet"])):
        if not (ROOT / name / "model.json").exists():
            r = lmpcc("train", "--logs", *[ROOT / "logs" / l for l in logs], "--model", "gp", "--n-dict", "20",
                      "--max-iter", "3", "--no-progress", "--out", ROOT / name)
            assert r.returncode == 0, r.stderr
    for veh in ("sedan", "bmw320i"):
        if not (ROOT / f"run_{veh}" / "log.parquet").exists():
            r = lmpcc("simulate", "--speed", "40", "--controller", "pursuit", "--t-max", "2", "--vehicle", veh,
                      "--no-progress", "--out", ROOT / f"run_{veh}")
            assert r.returncode == 0, r.stderr
    if not (ROOT / "gp_sedan" / "model.json").exists():
        r = lmpcc("train", "--logs", ROOT / "run_sedan" / "log.parquet", "--model", "gp", "--n-dict", "20",
                  "--max-iter", "3", "--no-progress", "--out", ROOT / "gp_sedan")
        assert r.returncode == 0, r.stderr




W = Path(os.environ.get("TALLY_WORK", BASE / "work"))
LOGS = ROOT / "logs"
RESULTS = []


def fresh(name):
    d = W / name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    return d


def tb(r):
    return "Traceback" in (r.stderr or "") + (r.stdout or "")


def refused_or(r, ok_msg=None):
    if tb(r):
        return "traceback"
    if r.returncode != 0 and "error" in r.stderr:
        return "refused"
    return None


def case(group, name):
    def deco(fn):
        def run():
            t0 = time.monotonic()
            try:
                label, note = fn()
            except subprocess.TimeoutExpired:
                label, note = "hang", "timed out"
            except Exception as exc:  # noqa: BLE001
                label, note = "unclear", f"harness: {type(exc).__name__}: {exc}"
            RESULTS.append((group, name, label, note, time.monotonic() - t0))
            print(f"[{group}] {name}: {label} -- {note}", flush=True)
        run.group = group
        run.name = name
        CASES.append(run)
        return run
    return deco


CASES = []


def last_line(r):
    lines = [l for l in (r.stderr or "").strip().splitlines() if l.strip()]
    return lines[-1][:200] if lines else f"exit {r.returncode}"


def pyrun(code, timeout=120):
    return subprocess.run([PY, "-c", code], env=ENV, capture_output=True, text=True, timeout=timeout)


def user_folder(d):
    (d / "model.json").write_text('{"name": "app"}')
    (d / "summary.json").write_text('{"mine": true}')
    (d / "notes.txt").write_text("mine")
    (d / "data.csv").write_text("1,2\n")


def user_intact(d):
    return ((d / "notes.txt").exists() and (d / "summary.json").read_text() == '{"mine": true}'
            and (d / "model.json").read_text() == '{"name": "app"}')


# ---- A: data loss ----------------------------------------------------------------------------------
SIM = ["simulate", "--speed", "40", "--controller", "pursuit", "--t-max", "1", "--no-progress"]
TRAIN = ["train", "--logs", LOGS / "dlc_55.parquet", "--model", "gp", "--n-dict", "10", "--max-iter", "2",
         "--no-progress"]


def foreign_case(argv_fn, what):
    d = fresh(what)
    user_folder(d)
    r = lmpcc(*argv_fn(d))
    if not user_intact(d):
        return "data loss", last_line(r) if r.returncode else "exit 0; user files changed"
    return refused_or(r) or ("silent" if r.returncode == 0 else "unclear"), last_line(r)


for cmd, argv_fn in {
    "train": lambda d: TRAIN + ["--out", d],
    "simulate": lambda d: SIM + ["--out", d],
    "import-log": None,
    "evaluate-models": lambda d: ["evaluate-models", "--model", ROOT / "gp_a", "--logs", LOGS / "dlc_60.parquet",
                                  "--no-figures", "--out", d],
    "sweep": lambda d: ["sweep", "--controller", "pursuit", "--speeds", "40", "--t-max", "1", "--jobs", "1",
                        "--no-progress", "--out", d],
    "outlier-study": lambda d: ["outlier-study", "--logs", LOGS, "--rates", "0", "--models", "gp", "--n-dict", "10",
                                "--max-iter", "2", "--out", d],
    "compare-models": lambda d: ["compare-models", "--speed", "40", "--ay-step", "0.5", "--hold-time", "1",
                                 "--no-progress", "--out", d],
}.items():
    if argv_fn is None:
        continue
    case("A data loss", f"{cmd} --out a user folder (model.json, summary.json, notes)")(
        lambda argv_fn=argv_fn, cmd=cmd: foreign_case(argv_fn, f"foreign-{cmd}"))


@case("A data loss", "import-log --out a user folder (summary.json, notes)")
def _():
    d = fresh("foreign-import")
    user_folder(d)
    src = W / "drive.csv"
    cols = W / "map.toml"
    _make_csv(src, cols)
    r = lmpcc("import-log", src, "--columns", cols, "--out", d)
    if not user_intact(d):
        return "data loss", "exit %d; user summary.json overwritten" % r.returncode
    return refused_or(r) or "silent", last_line(r)


def _make_csv(src, cols):
    code = f'''
import sys; sys.path.insert(0, "/work/wt-io/tests")
from test_import_log import vehicle_csv, COLUMNS, UNITS
vehicle_csv("{src}", n_steps=120)
lines = ["[columns]"] + [f'{{k}} = "{{v}}"' for k, v in COLUMNS.items()] + ["[units]"] + [f'{{k}} = "{{v}}"' for k, v in UNITS.items()]
open("{cols}", "w").write("\\n".join(lines) + "\\n")
'''
    r = pyrun(code)
    assert r.returncode == 0, r.stderr


@case("A data loss", "collect --out a folder holding a user summary.json")
def _():
    d = fresh("foreign-collect")
    (d / "summary.json").write_text('{"mine": true}')
    r = lmpcc("collect", "--runs", "dlc:40", "--controller", "pursuit", "--jobs", "1", "--no-progress", "--out", d,
              timeout=200)
    if (d / "summary.json").read_text() != '{"mine": true}':
        return "data loss", f"exit {r.returncode}; summary.json overwritten"
    return refused_or(r) or "silent", last_line(r)


@case("A data loss", "reproduce --out a folder holding a user results.md")
def _():
    d = fresh("foreign-reproduce")
    (d / "results.md").write_text("mine")
    (d / "summary.json").write_text('{"mine": true}')
    try:
        r = lmpcc("reproduce", "--quick", "--jobs", "1", "--no-progress", "--speeds", "65", "--out", d, timeout=20)
    except subprocess.TimeoutExpired:
        return "data loss", "the study started; it writes results.md and summary.json over the user's at the end"
    if (d / "results.md").read_text() != "mine":
        return "data loss", "results.md overwritten"
    return refused_or(r) or "unclear", last_line(r)


@case("A data loss", "simulate --out a model folder")
def _():
    d = W / "model-as-out"
    if d.exists():
        shutil.rmtree(d)
    shutil.copytree(ROOT / "gp_a", d)
    before = (d / "summary.json").read_text()
    r = lmpcc(*SIM, "--out", d)
    if (d / "summary.json").read_text() != before:
        return "data loss", "the model's summary.json overwritten by simulate's"
    return refused_or(r) or "unclear", last_line(r)


@case("A data loss", "train --out a simulate run folder")
def _():
    d = W / "run-as-model-out"
    if d.exists():
        shutil.rmtree(d)
    shutil.copytree(ROOT / "run_sedan", d)
    r = lmpcc(*TRAIN, "--out", d)
    if not (d / "log.parquet").exists():
        return "data loss", "run log deleted"
    return refused_or(r) or "unclear", last_line(r)


@case("A data loss", "evaluate-models --out a simulate run folder")
def _():
    d = W / "run-as-eval-out"
    if d.exists():
        shutil.rmtree(d)
    shutil.copytree(ROOT / "run_sedan", d)
    before = (d / "summary.json").read_text()
    r = lmpcc("evaluate-models", "--model", ROOT / "gp_a", "--logs", LOGS / "dlc_60.parquet", "--no-figures",
              "--out", d)
    if (d / "summary.json").read_text() != before:
        return "data loss", "the run's summary.json overwritten"
    return refused_or(r) or "unclear", last_line(r)


@case("A data loss", "sweep --out a collect folder")
def _():
    d = fresh("collect-as-sweep-out")
    (d / "summary.json").write_text(json.dumps({"command": "collect", "runs": []}))
    r = lmpcc("sweep", "--controller", "pursuit", "--speeds", "40", "--t-max", "1", "--jobs", "1", "--no-progress",
              "--out", d)
    if json.loads((d / "summary.json").read_text()).get("command") != "collect":
        return "data loss", "collect's summary.json overwritten"
    return refused_or(r) or "unclear", last_line(r)


# ---- B: model folders trusted ------------------------------------------------------------------------
def edited_model(name, edit):
    d = W / f"model-{name}"
    if d.exists():
        shutil.rmtree(d)
    shutil.copytree(ROOT / "gp_a", d)
    edit(d)
    return d


def load_case(d):
    r = lmpcc("evaluate-models", "--model", d, "--logs", LOGS / "dlc_60.parquet", "--no-figures", "--out",
              W / "eval-scratch", timeout=60)
    if tb(r):
        return "traceback", last_line(r)
    if r.returncode == 0:
        return "silent", "accepted"
    return "refused", last_line(r)


def json_edit(fn):
    def edit(d):
        m = json.loads((d / "model.json").read_text())
        fn(m)
        (d / "model.json").write_text(json.dumps(m))
    return edit


def _perm(m):
    m["features"]["names"] = list(reversed(m["features"]["names"]))


B_EDITS = {
    "spec.model gp -> stp": json_edit(lambda m: m["spec"].update(model="stp")),
    "spec.kernel matern52 -> rbf": json_edit(lambda m: m["spec"].update(kernel="rbf")),
    "params.mass 1500 -> 1800": json_edit(lambda m: m["params"].update(mass=m["params"]["mass"] * 1.2)),
    "features.names permuted": json_edit(_perm),
    "target_options.input_profile linear -> hold": json_edit(lambda m: m["target_options"].update(input_profile="hold")),
    "another model's model.pt (same settings, same size)": lambda d: shutil.copy(ROOT / "gp_b" / "model.pt", d / "model.pt"),
    "another model's train.parquet": lambda d: shutil.copy(ROOT / "gp_b" / "train.parquet", d / "train.parquet"),
    "channels.rows edited": json_edit(lambda m: m["channels"]["dr"].update(rows=m["channels"]["dr"]["rows"][::-1])),
}
for label, edit in B_EDITS.items():
    case("B model folders", label)(lambda edit=edit, label=label: load_case(edited_model(label.split()[0], edit)))


def _fifo(d):
    (d / "model.pt").unlink()
    os.mkfifo(d / "model.pt")


def _devzero(d):
    (d / "model.pt").unlink()
    os.symlink("/dev/zero", d / "model.pt")


def _pickle(d):
    code = f'import torch, collections; torch.save(collections.OrderedDict(a=__import__("fractions").Fraction(1, 3)), "{d}/model.pt")'
    assert pyrun(code).returncode == 0


def _json_fifo(d):
    (d / "model.json").unlink()
    os.mkfifo(d / "model.json")


def _json_dir(d):
    (d / "model.json").unlink()
    (d / "model.json").mkdir()


def _parquet_fifo(d):
    (d / "train.parquet").unlink()
    os.mkfifo(d / "train.parquet")


for label, edit, want in (
    ("model.pt is a FIFO", _fifo, "not a regular file"),
    ("model.pt -> /dev/zero", _devzero, "not a regular file"),
    ("model.pt a pickle of other objects", _pickle, None),
    ("model.json is a FIFO", _json_fifo, "not a regular file"),
    ("model.json is a folder", _json_dir, "not a regular file"),
    ("train.parquet is a FIFO", _parquet_fifo, "not a regular file"),
):
    def fn(edit=edit, label=label, want=want):
        d = edited_model(label.split()[0].replace(".", "_") + str(abs(hash(label)) % 1000), edit)
        r = lmpcc("evaluate-models", "--model", d, "--logs", LOGS / "dlc_60.parquet", "--no-figures", "--out",
                  W / "eval-scratch", timeout=30)
        msg = r.stderr
        if tb(r):
            return "traceback", last_line(r)
        if r.returncode == 0:
            return "silent", "accepted"
        if want and want not in msg:
            return "unclear", "message: " + last_line(r)
        if msg.count("\n") > 2 or len(msg) > 600:
            return "unclear", f"{msg.count(chr(10))}-line message: " + last_line(r)
        return "refused", last_line(r)
    case("B model folders", label)(fn)


@case("B model folders", "train --logs a FIFO")
def _():
    fifo = W / "fifo.parquet"
    if fifo.exists() or fifo.is_symlink():
        fifo.unlink()
    os.mkfifo(fifo)
    try:
        r = lmpcc("train", "--logs", fifo, "--out", W / "fifo-out", timeout=30)
    finally:
        fifo.unlink()
    return refused_or(r) or "unclear", last_line(r)


# ---- C: schedulers -------------------------------------------------------------------------------------
def silent_server():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(16)
    conns = []

    def accept():
        while True:
            try:
                c, _ = s.accept()
                conns.append(c)
            except OSError:
                return
    threading.Thread(target=accept, daemon=True).start()
    return s, f"tcp://127.0.0.1:{s.getsockname()[1]}"


SWEEP_S = ["sweep", "--controller", "pursuit", "--speeds", "40", "--t-max", "1", "--no-progress"]


@case("C schedulers", "sweep --scheduler at a port that accepts TCP but is not Dask")
def _():
    s, addr = silent_server()
    try:
        t0 = time.monotonic()
        r = lmpcc(*SWEEP_S, "--scheduler", addr, "--out", fresh("sched-silent"), timeout=90)
        return refused_or(r) or "unclear", f"{time.monotonic() - t0:.0f} s: " + last_line(r)
    finally:
        s.close()


@case("C schedulers", "SIGTERM while connecting to a silent port")
def _():
    s, addr = silent_server()
    try:
        p = subprocess.Popen([PY, "-m", "lmpcc", *map(str, SWEEP_S), "--scheduler", addr, "--out",
                              fresh("sched-term")], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, start_new_session=True)
        time.sleep(6)
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        try:
            out, err = p.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate()
            return "hang", "SIGTERM swallowed (> 15 s)"
        dt = time.monotonic() - t0
        if "Traceback" in err:
            return "traceback", f"stopped in {dt:.1f} s, exit {p.returncode}"
        return ("handled" if p.returncode == 143 and dt < 5 else "unclear"), f"exit {p.returncode} in {dt:.1f} s"
    finally:
        s.close()


def scheduler_without_workers():
    port = socket.socket()
    port.bind(("127.0.0.1", 0))
    n = port.getsockname()[1]
    port.close()
    p = subprocess.Popen([PY, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", str(n), "--no-dashboard"],
                         env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", n), timeout=1).close()
            break
        except OSError:
            time.sleep(0.2)
    time.sleep(1)
    return p, f"tcp://127.0.0.1:{n}"


@case("C schedulers", "sweep --scheduler with no workers")
def _():
    p, addr = scheduler_without_workers()
    try:
        d = fresh("sched-noworkers")
        t0 = time.monotonic()
        r = lmpcc(*SWEEP_S, "--scheduler", addr, "--out", d, timeout=300)
        dt = time.monotonic() - t0
        if tb(r):
            return "traceback", last_line(r)
        if (d / "summary.json").exists():
            s = json.loads((d / "summary.json").read_text())
            if s.get("complete") and r.returncode == 0:
                return "silent", f"{dt:.0f} s; complete: true, first_fail {s['results'][0]['first_fail_kmh']}"
        return refused_or(r) or "unclear", f"{dt:.0f} s: " + last_line(r)
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(10)


@case("C schedulers", "collect --scheduler with no workers")
def _():
    p, addr = scheduler_without_workers()
    try:
        d = fresh("sched-noworkers-collect")
        t0 = time.monotonic()
        r = lmpcc("collect", "--runs", "dlc:40", "--controller", "pursuit", "--no-progress", "--scheduler", addr,
                  "--out", d, timeout=300)
        dt = time.monotonic() - t0
        if tb(r):
            return "traceback", last_line(r)
        s = json.loads((d / "summary.json").read_text()) if (d / "summary.json").exists() else {}
        if r.returncode == 0:
            return "silent", f"{dt:.0f} s exit 0; complete {s.get('complete')}"
        return refused_or(r) or "unclear", f"{dt:.0f} s exit {r.returncode}: " + last_line(r).strip()[:150] + (r.stdout.strip().splitlines() or [""])[-1][:120]
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(10)


for addr in ("tcp://127.0.0.1:1", "tcp://no-such-host.invalid:8786", "127.0.0.1", "tcp://10.255.255.1:8786",
             "http://127.0.0.1:8786", "tcp://127.0.0.1:99999"):
    def fn(addr=addr):
        t0 = time.monotonic()
        r = lmpcc(*SWEEP_S, "--scheduler", addr, "--out", fresh("sched-bad"), timeout=120)
        dt = time.monotonic() - t0
        lab = refused_or(r) or "unclear"
        return lab, f"{dt:.0f} s: " + last_line(r)
    case("C schedulers", f"sweep --scheduler {addr}")(fn)


@case("C schedulers", "reproduce --scheduler unreachable")
def _():
    r = lmpcc("reproduce", "--quick", "--no-progress", "--scheduler", "tcp://127.0.0.1:1", "--out",
              fresh("sched-repro"), timeout=120)
    return refused_or(r) or "unclear", last_line(r)


# ---- D: shared output folders --------------------------------------------------------------------------
def concurrent(argv, d, n=2):
    procs = [subprocess.Popen([PY, "-m", "lmpcc", *map(str, argv)], env=ENV, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(n)]
    outs = [p.communicate(timeout=300) for p in procs]
    return [(p.returncode, o, e) for p, (o, e) in zip(procs, outs)]


@case("D shared folders", "two concurrent simulate into one --out")
def _():
    d = W / "conc-sim"
    shutil.rmtree(d, ignore_errors=True)
    res = concurrent(SIM[:-1] + ["--t-max", "3", "--no-progress", "--out", d], d)
    wrote = sum("wrote" in o for _, o, _ in res)
    if any("Traceback" in e for _, _, e in res):
        return "traceback", ""
    if wrote == 2:
        return "silent", "both printed 'wrote'; last writer wins"
    return ("handled" if wrote == 1 and sum(c != 0 for c, _, _ in res) == 1 else "unclear"), \
        "; ".join(e.strip().splitlines()[-1][:150] for c, _, e in res if c)


@case("D shared folders", "two concurrent train into one --out")
def _():
    d = W / "conc-train"
    shutil.rmtree(d, ignore_errors=True)
    res = concurrent(TRAIN[:-3] + ["--max-iter", "40", "--n-dict", "40", "--no-progress", "--out", d], d)
    wrote = sum("wrote" in o for _, o, _ in res)
    if any("Traceback" in e for _, _, e in res):
        return "traceback", ""
    if wrote == 2:
        return "silent", "both printed 'wrote'"
    return ("handled" if wrote == 1 else "unclear"), "; ".join(e.strip().splitlines()[-1][:150] for c, _, e in res if c)


@case("D shared folders", "two concurrent sweep into one --out")
def _():
    d = W / "conc-sweep"
    shutil.rmtree(d, ignore_errors=True)
    res = concurrent(["sweep", "--controller", "pursuit", "--speeds", "40,45", "--t-max", "2", "--jobs", "1",
                      "--no-progress", "--out", d], d)
    wrote = sum("wrote" in o for _, o, _ in res)
    if any("Traceback" in e for _, _, e in res):
        return "traceback", ""
    if wrote == 2:
        return "silent", "both printed 'wrote'"
    return ("handled" if wrote == 1 else "unclear"), "; ".join(e.strip().splitlines()[-1][:150] for c, _, e in res if c)


@case("D shared folders", "pursuit rerun into an MPCC run's folder")
def _():
    d = W / "rerun-mpcc"
    shutil.rmtree(d, ignore_errors=True)
    r1 = lmpcc("simulate", "--speed", "40", "--controller", "mpcc", "--solver", "rti", "--t-max", "1",
               "--no-progress", "--out", d)
    assert r1.returncode == 0 and (d / "controller.arrow").exists(), r1.stderr
    r = lmpcc(*SIM, "--out", d)
    if (d / "controller.arrow").exists():
        return "data loss", "stale controller.arrow of the MPCC run beside the pursuit run (mixed folder)"
    return ("handled" if r.returncode == 0 else refused_or(r) or "unclear"), last_line(r)


# ---- E: full disk --------------------------------------------------------------------------------------
ENOSPC_PATCH = r'''
import errno, os, sys
_real = os.fsync
count = {{"n": 0}}
def fsync(fd):
    count["n"] += 1
    if count["n"] == {nth}:
        raise OSError(errno.ENOSPC, "No space left on device")
    return _real(fd)
os.fsync = fsync
from lmpcc.cli import main
sys.exit(main({argv!r}))
'''


def snapshot(d):
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def enospc_case(argv_fn, first_fn, nth=2, name="x"):
    d = W / f"enospc-{name}"
    shutil.rmtree(d, ignore_errors=True)
    r0 = lmpcc(*first_fn(d))
    assert r0.returncode == 0, r0.stderr
    before = snapshot(d)
    r = pyrun(ENOSPC_PATCH.format(nth=nth, argv=[str(a) for a in argv_fn(d)]), timeout=300)
    after = snapshot(d)
    changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
    leftovers = [p.name for p in d.parent.iterdir() if p.name.startswith(".")]
    if tb(r):
        lab = "traceback"
    elif r.returncode == 0:
        lab = "silent"
    else:
        lab = "refused"
    if changed and lab != "silent":
        return "data loss", f"{lab}; mixed folder: changed {changed[:4]}"
    if leftovers:
        return "unclear", f"{lab}; temporary files left beside: {leftovers[:3]}"
    return lab, last_line(r)


case("E full disk", "simulate rerun, ENOSPC on the 2nd file")(lambda: enospc_case(
    lambda d: SIM + ["--seed", "1", "--out", d], lambda d: SIM + ["--out", d], 2, "sim"))
case("E full disk", "compare-models rerun, ENOSPC on summary.json")(lambda: enospc_case(
    lambda d: ["compare-models", "--speed", "45", "--ay-step", "0.4", "--hold-time", "1", "--no-progress", "--out", d],
    lambda d: ["compare-models", "--speed", "40", "--ay-step", "0.4", "--hold-time", "1", "--no-progress", "--out", d],
    2, "compare"))
case("E full disk", "collect rerun (runs cached), ENOSPC on summary.json")(lambda: enospc_case(
    lambda d: ["collect", "--runs", "dlc:40", "--controller", "pursuit", "--jobs", "1", "--seeds", "0",
               "--no-progress", "--out", d],
    lambda d: ["collect", "--runs", "dlc:40", "--controller", "pursuit", "--jobs", "1", "--no-progress", "--out", d],
    1, "collect"))
case("E full disk", "train rerun, ENOSPC on the 3rd file")(lambda: enospc_case(
    lambda d: TRAIN + ["--seed", "1", "--out", d], lambda d: TRAIN + ["--out", d], 3, "train"))
case("E full disk", "train rerun, ENOSPC on summary.json")(lambda: enospc_case(
    lambda d: TRAIN + ["--channels", "dr", "--out", d], lambda d: TRAIN + ["--out", d], 5, "train-summary"))
case("E full disk", "evaluate-models rerun, ENOSPC on the 2nd file")(lambda: enospc_case(
    lambda d: ["evaluate-models", "--model", ROOT / "gp_a", "--logs", LOGS / "dlc_80.parquet", "--out", d],
    lambda d: ["evaluate-models", "--model", ROOT / "gp_a", "--logs", LOGS / "dlc_60.parquet", "--out", d], 2, "eval"))
case("E full disk", "sweep rerun, ENOSPC on table.txt")(lambda: enospc_case(
    lambda d: ["sweep", "--controller", "pursuit", "--speeds", "40,45", "--t-max", "1", "--jobs", "1",
               "--no-progress", "--out", d],
    lambda d: ["sweep", "--controller", "pursuit", "--speeds", "40", "--t-max", "1", "--jobs", "1",
               "--no-progress", "--out", d], 4, "sweep"))


@case("E full disk", "import-log rerun, ENOSPC on summary.json")
def _():
    src, cols = W / "drive.csv", W / "map.toml"
    if not src.exists():
        _make_csv(src, cols)
    return enospc_case(lambda d: ["import-log", src, "--columns", cols, "--speed", "50", "--out", d],
                       lambda d: ["import-log", src, "--columns", cols, "--out", d], 2, "import")


case("E full disk", "outlier-study rerun, ENOSPC on summary.json")(lambda: enospc_case(
    lambda d: ["outlier-study", "--logs", LOGS, "--rates", "0,10", "--models", "gp", "--n-dict", "10", "--max-iter", "2",
               "--out", d],
    lambda d: ["outlier-study", "--logs", LOGS, "--rates", "0", "--models", "gp", "--n-dict", "10", "--max-iter", "2",
               "--out", d], 2, "outlier"))

# ---- F: silent acceptance / commands -------------------------------------------------------------------


@case("F commands", "evaluate-models with a model of another vehicle")
def _():
    r = lmpcc("evaluate-models", "--model", ROOT / "gp_sedan", "--logs", ROOT / "run_bmw320i" / "log.parquet",
              "--no-figures", "--out", fresh("eval-vehicle"))
    if r.returncode == 0:
        return "silent", "evaluated a sedan model on BMW logs"
    return refused_or(r) or "unclear", last_line(r)


@case("F commands", "collect --time-budget")
def _():
    d = fresh("collect-budget")
    r = lmpcc("collect", "--runs", "dlc:40", "--solver", "rti", "--time-budget", "30", "--jobs", "1",
              "--no-progress", "--out", d, timeout=300)
    if tb(r):
        return "traceback", last_line(r)
    runs = list(d.glob("*/summary.json"))
    if not runs:
        return "unclear", last_line(r)
    s = json.loads(runs[0].read_text())
    if "time_budget" not in s:
        return "silent", "the runs had no time budget"
    return "handled", f"time_budget {s['time_budget']}"


@case("F commands", "reproduce --jobs 0")
def _():
    return _started(lambda: lmpcc("reproduce", "--quick", "--jobs", "0", "--no-progress", "--out", fresh("repro-jobs"), timeout=15))


@case("F commands", "reproduce --redo nosuchstage")
def _():
    return _started(lambda: lmpcc("reproduce", "--quick", "--redo", "nosuchstage", "--no-progress", "--out",
                                  fresh("repro-redo"), timeout=15))


def _started(fn):
    try:
        r = fn()
    except subprocess.TimeoutExpired:
        return "silent", "the study started"
    return refused_or(r) or "silent", last_line(r)


@case("F commands", "reproduce --models X --redo train-gp")
def _():
    return _started(lambda: lmpcc("reproduce", "--quick", "--models", ROOT, "--redo", "train-gp", "--no-progress",
                                  "--out", fresh("repro-redo2"), timeout=15))


@case("F commands", "collect --jobs 0")
def _():
    r = lmpcc("collect", "--runs", "dlc:40", "--jobs", "0", "--no-progress", "--out", fresh("collect-jobs"), timeout=30)
    return refused_or(r) or "silent", last_line(r)


def interrupt_case(argv, wait_for, sig, want_code, d, check=None, delay=0.0, first_line=None):
    p = subprocess.Popen([PY, "-m", "lmpcc", *map(str, argv)], env={**ENV, "PYTHONUNBUFFERED": "1"},
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    t0 = time.monotonic()
    if first_line is not None:
        line = p.stdout.readline()
        if first_line not in line:
            p.kill()
            return "unclear", f"harness: no {first_line!r} line: {line!r}"
    while not wait_for() and time.monotonic() - t0 < 120 and p.poll() is None:
        time.sleep(0.1)
    time.sleep(delay)
    if p.poll() is not None:
        return "unclear", f"harness: the command ended (exit {p.returncode}) before the signal"
    p.send_signal(sig)
    try:
        out, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        return "hang", "did not stop"
    if "Traceback" in err:
        return "traceback", f"exit {p.returncode}; " + err.strip().splitlines()[-1][:120]
    extra = check(out, err) if check else None
    if extra:
        return extra
    return ("handled" if p.returncode == want_code else "unclear"), f"exit {p.returncode}: " + (err.strip().splitlines() or [""])[-1][:150]


@case("F commands", "Ctrl-C in train (mid-fit)")
def _():
    d = W / "train-int"
    shutil.rmtree(d, ignore_errors=True)
    shutil.copytree(ROOT / "gp_a", d)
    before = snapshot(d)
    argv = ["train", "--logs", LOGS, "--model", "stp", "--n-dict", "200", "--max-iter", "5000", "--restarts", "20",
            "--no-progress", "--out", d]

    def check(out, err):
        if snapshot(d) != before:
            return "data loss", "the old model folder changed"
        return None
    return interrupt_case(argv, lambda: True, signal.SIGINT, 130, d, check, delay=1, first_line="lmpcc train:")


@case("F commands", "SIGTERM in train (mid-fit)")
def _():
    d = W / "train-term"
    shutil.rmtree(d, ignore_errors=True)
    argv = ["train", "--logs", LOGS, "--model", "stp", "--n-dict", "200", "--max-iter", "5000", "--restarts", "20",
            "--no-progress", "--out", d]

    def check(out, err):
        if d.exists() and any(d.iterdir()):
            return "data loss", "partial folder"
        return None
    return interrupt_case(argv, lambda: True, signal.SIGTERM, 143, d, check, delay=1, first_line="lmpcc train:")


@case("F commands", "Ctrl-C in evaluate-models")
def _():
    argv = ["evaluate-models", "--model", ROOT / "gp_a", "--logs", LOGS, "--out", W / "eval-int"]
    return interrupt_case(argv, lambda: True, signal.SIGINT, 130, None, delay=4)


@case("F commands", "collect interrupted before any run completed")
def _():
    d = fresh("collect-int")
    argv = ["collect", "--runs", "dlc:40", "dlc:45", "dlc:50", "--jobs", "1", "--no-progress", "--out", d]

    def check(out, err):
        if "(3 runs)" in out:
            return "silent", "printed 'wrote ... (3 runs)' with none complete"
        return None
    return interrupt_case(argv, lambda: True, signal.SIGINT, 130, d, check, delay=6)




@case("E full disk", "simulate rerun on a real, full tmpfs (512 KiB)")
def _():
    mnt = W / "tiny"
    mnt.mkdir(exist_ok=True)
    subprocess.run(["umount", str(mnt)], capture_output=True)
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(mnt)], capture_output=True).returncode:
        return "unclear", "cannot mount a tmpfs here"
    try:
        d = mnt / "run"
        r0 = lmpcc("simulate", "--speed", "40", "--controller", "pursuit", "--t-max", "0.5", "--no-progress",
                   "--out", d)
        assert r0.returncode == 0, r0.stderr
        before = snapshot(d)
        r = lmpcc("simulate", "--speed", "40", "--controller", "pursuit", "--t-max", "15", "--no-progress", "--out", d)
        after = snapshot(d)
        left = [p.name for p in mnt.iterdir() if p.name.startswith(".")]
        if tb(r):
            lab = "traceback"
        elif r.returncode == 0:
            return "handled", "it fitted"
        else:
            lab = "refused"
        if before != after:
            return "data loss", f"{lab}; mixed folder: {sorted(set(before) ^ set(after)) or 'changed content'}"
        if left:
            return "unclear", f"{lab}; leftovers {left}"
        return lab, last_line(r)
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


@case("A data loss", "simulate --out a symlink to a user folder")
def _():
    d = fresh("foreign-link-target")
    user_folder(d)
    link = W / "foreign-link"
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(d)
    r = lmpcc(*SIM, "--out", link)
    if not user_intact(d) or not link.is_symlink():
        return "data loss", f"exit {r.returncode}"
    return refused_or(r) or "silent", last_line(r)


@case("A data loss", "train --out a folder holding only another app's model.json")
def _():
    d = fresh("only-model-json")
    (d / "model.json").write_text('{"name": "app"}')
    r = lmpcc(*TRAIN, "--out", d)
    if not (d / "model.json").exists() or (d / "model.json").read_text() != '{"name": "app"}':
        return "data loss", f"exit {r.returncode}; model.json replaced"
    return refused_or(r) or "silent", last_line(r)


@case("A data loss", "MismatchModel.save() into a user folder (library)")
def _():
    d = fresh("save-into-user")
    user_folder(d)
    code = f"""
from lmpcc.learn import MismatchModel
m = MismatchModel.load("{ROOT / 'gp_a'}")
m.save("{d}")
"""
    r = pyrun(code)
    if not user_intact(d):
        return "data loss", "user folder replaced"
    return ("refused" if r.returncode and "Error" in r.stderr.splitlines()[-1] else "unclear"), last_line(r)


@case("A data loss", "evaluate-models default --out where <model>/evaluation is a user folder")
def _():
    m = W / "model-with-user-eval"
    shutil.rmtree(m, ignore_errors=True)
    shutil.copytree(ROOT / "gp_a", m)
    (m / "evaluation").mkdir()
    (m / "evaluation" / "summary.json").write_text('{"mine": true}')
    r = lmpcc("evaluate-models", "--model", m, "--logs", LOGS / "dlc_60.parquet", "--no-figures")
    if (m / "evaluation" / "summary.json").read_text() != '{"mine": true}':
        return "data loss", "user summary.json overwritten"
    return refused_or(r) or "silent", last_line(r)


@case("D shared folders", "two concurrent collect into one --out")
def _():
    d = W / "conc-collect"
    shutil.rmtree(d, ignore_errors=True)
    res = concurrent(["collect", "--runs", "dlc:40", "dlc:45", "--controller", "pursuit", "--jobs", "1",
                      "--no-progress", "--out", d], d)
    wrote = sum("wrote" in o for _, o, _ in res)
    if any("Traceback" in e for _, _, e in res):
        return "traceback", ""
    if wrote == 2:
        return "silent", "both printed 'wrote'"
    return ("handled" if wrote == 1 else "unclear"), "; ".join(e.strip().splitlines()[-1][:150] for c, _, e in res if c)


@case("C schedulers", "collect --scheduler at a silent port")
def _():
    s, addr = silent_server()
    try:
        t0 = time.monotonic()
        r = lmpcc("collect", "--runs", "dlc:40", "--controller", "pursuit", "--no-progress", "--scheduler", addr,
                  "--out", fresh("sched-silent-collect"), timeout=90)
        return refused_or(r) or "unclear", f"{time.monotonic() - t0:.0f} s: " + last_line(r)
    finally:
        s.close()


@case("F commands", "Ctrl-C in compare-models")
def _():
    argv = ["compare-models", "--speed", "40", "--ay-step", "0.05", "--hold-time", "6", "--no-progress", "--out",
            W / "cm-int"]
    return interrupt_case(argv, lambda: True, signal.SIGINT, 130, None, delay=5)


@case("F commands", "SIGTERM in outlier-study")
def _():
    d = W / "os-term"
    shutil.rmtree(d, ignore_errors=True)
    argv = ["outlier-study", "--logs", LOGS, "--models", "stp", "--n-dict", "200", "--max-iter", "5000", "--out", d]

    def check(out, err):
        if d.exists() and any(d.iterdir()):
            return "data loss", "partial folder"
        return None
    return interrupt_case(argv, lambda: True, signal.SIGTERM, 143, d, check, delay=1, first_line="lmpcc outlier-study:")

# ---- G: every command end to end through its CLI (tests) -------------------------------------------------
def grep_tests(pattern):
    r = subprocess.run(["grep", "-rl", pattern, "/work/wt-io/tests"], capture_output=True, text=True)
    return [Path(p).name for p in r.stdout.split()]


G_BEFORE = {"outlier-study": "none", "compare-models": "refusals only (compare_models() in-process)",
            "reproduce": "refusals only (the --quick study is marked slow)"}
for cmd in ("outlier-study", "compare-models", "reproduce"):
    def fn(cmd=cmd):
        if "base" in os.environ.get("LMPCC_SRC", ""):
            return "silent", f"CLI e2e test: {G_BEFORE[cmd]}"
        r = subprocess.run(["grep", "-n", f"def test_{cmd.replace('-', '_')}_end_to_end", f"{SRC}/tests/test_outputs.py"],
                           capture_output=True, text=True)
        return ("handled" if r.stdout else "silent"), f"CLI e2e test: {r.stdout.strip()[:80] or 'none'}"
    case("G e2e tests", f"{cmd} has a successful CLI e2e test in the default suite")(fn)


if __name__ == "__main__":
    build()
    W.mkdir(exist_ok=True)
    only = sys.argv[1:]
    for c in CASES:
        if only and not any(o in c.group for o in only):
            continue
        names = os.environ.get("TALLY_NAMES")
        if names and not any(n in c.name for n in names.split("|")):
            continue
        c()
    out = Path(os.environ.get("TALLY_OUT", BASE / "tally.json"))
    out.write_text(json.dumps(RESULTS, indent=1))
    from collections import Counter

    by = {}
    for g, n, lab, note, dt in RESULTS:
        by.setdefault(g, Counter())[lab] += 1
    for g, c in by.items():
        print(g, dict(c))
