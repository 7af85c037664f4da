"""The spec-hash cache and the runner: reruns skip complete runs, --force redoes them, errors are not cached."""

from __future__ import annotations

import dataclasses
import json
import os
import stat
import time

import pytest

from lmpcc.simulation import SimulationSpec
from lmpcc.study.cache import RunCache, TaskOutput, spec_key
from lmpcc.study.runner import Runner


@dataclasses.dataclass(frozen=True)
class Toy:
    x: float
    name: str = "a"


CALLS: list[float] = []


def toy_task(spec: Toy) -> TaskOutput:
    CALLS.append(spec.x)
    if spec.x < 0:
        raise RuntimeError("negative x")
    return TaskOutput({"y": 2 * spec.x}, {"out.txt": f"{spec.x}".encode(), "sub/deep.bin": b"\x00\x01"})


def test_spec_key_covers_every_field_and_spells_numbers_once():
    a = SimulationSpec(speed_kmh=60)
    assert spec_key(a) == spec_key(SimulationSpec(speed_kmh=60.0))
    keys = {spec_key(a)}
    for change in ({"seed": 1}, {"mu": 0.9}, {"solver": "sqp"}, {"t_max": 3.0}, {"controller": "oracle"}):
        keys.add(spec_key(dataclasses.replace(a, **change)))
    assert len(keys) == 6
    assert spec_key(Toy(1.0)) != spec_key(Toy(1.0, "b"))
    with pytest.raises(TypeError):
        spec_key({"x": 1})


def test_fields_added_later_keep_the_old_keys_until_set():
    """``max_failures`` (hashed when set) and ``codegen`` (never hashed) leave a default spec's key as
    it was before they existed: the digest of the fields without them."""
    import hashlib
    import json

    from lmpcc.study.cache import CACHE_VERSION, _type_name, canonical

    a = SimulationSpec(speed_kmh=60)
    fields = {k: v for k, v in canonical(a).items()}
    assert "max_failures" not in fields and "codegen" not in fields
    doc = {"cache_version": CACHE_VERSION, "type": _type_name(a), "fields": fields}
    old = hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    assert spec_key(a) == old == spec_key(dataclasses.replace(a, codegen=True))
    assert spec_key(dataclasses.replace(a, max_failures=40)) != old
    with pytest.raises(ValueError, match="max_failures = 0 is invalid"):
        SimulationSpec(max_failures=0)
    from lmpcc.simulation import make_controller, make_plant

    ctrl = make_controller("mpcc", make_plant("highfidelity"), max_failures=40)
    assert ctrl.params.solver.max_consecutive_failures == 40


def test_cache_put_get_and_incomplete_folders(tmp_path):
    cache = RunCache(tmp_path, layout=lambda s: f"toy/{s.name}/{s.x:g}")
    spec = Toy(1.5)
    assert cache.get(spec) is None
    folder = cache.put(spec, TaskOutput({"y": 3.0}, {"out.txt": b"1.5"}))
    assert folder.parent == tmp_path / "toy" / "a" and folder.name.startswith("1.5-")
    assert cache.get(spec) == {"y": 3.0}
    assert json.loads((folder / "spec.json").read_text())["spec"] == {"x": 1.5, "name": "a"}
    # files get the user's umask, not mkstemp's 0600
    mode = stat.S_IMODE(os.stat(folder / "result.json").st_mode)
    assert mode == 0o666 & ~_umask()
    (folder / "result.json").unlink()  # a run that did not finish
    assert cache.get(spec) is None
    cache.put(spec, TaskOutput({"y": 3.0}))
    assert not (folder / "out.txt").exists()  # the folder is replaced whole: no stale files
    with pytest.raises(ValueError, match="relative path"):
        cache.put(spec, TaskOutput({}, {"../escape": b""}))


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def test_runner_reuses_complete_runs_and_force_redoes_them(tmp_path):
    CALLS.clear()
    notes: list[str] = []
    cache = RunCache(tmp_path)
    specs = [Toy(1.0), Toy(2.0), Toy(-1.0), Toy(1.0)]
    with Runner(cache, log=notes.append) as runner:
        first = runner.run(specs, toy_task)
    assert [r.state for r in first] == ["done", "done", "error", "done"]
    assert first[0] is first[3] and sorted(CALLS) == [-1.0, 1.0, 2.0]  # identical specs run once
    assert "negative x" in first[2].error
    assert (first[1].folder / "sub" / "deep.bin").read_bytes() == b"\x00\x01"
    CALLS.clear()
    with Runner(cache, log=notes.append) as runner:
        again = runner.run(specs, toy_task)
    assert [r.state for r in again] == ["cached", "cached", "error", "cached"]
    assert again[1].result == {"y": 4.0} and CALLS == [-1.0]  # only the failed run is tried again
    assert any("2 of 3 run(s) already complete" in n for n in notes)
    CALLS.clear()
    with Runner(cache, force=True) as runner:
        assert [r.state for r in runner.run(specs[:2], toy_task)] == ["done", "done"]
    assert sorted(CALLS) == [1.0, 2.0]


def test_runner_refuses_bad_jobs():
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="--jobs"):
            Runner(None, jobs=bad)


def test_rerun_of_a_finished_three_seed_sweep_takes_under_5_percent(tmp_path):
    from lmpcc.study.sweep import format_table, run_sweep

    base = SimulationSpec(controller="pursuit", t_max=2.0)
    kw = dict(seeds=[0, 1, 2], jobs=1, out=tmp_path, progress=False, bisect=True, resolution=10.0)
    t0 = time.perf_counter()
    first = run_sweep(base, [30, 50], **kw)
    t_first = time.perf_counter() - t0
    notes: list[str] = []
    t0 = time.perf_counter()
    second = run_sweep(base, [30, 50], log=notes.append, **kw)
    t_second = time.perf_counter() - t0
    assert first["runs_done"] == 6 and second["runs_done"] == 0 and second["runs_cached"] == 6
    assert format_table(first) == format_table(second)
    print(f"rerun wall time {t_second:.3f} s / first {t_first:.2f} s = {t_second / t_first:.4f}")
    assert t_second < 0.05 * t_first, (t_first, t_second)
    assert any("6 of 6 run(s) already complete" in n for n in notes)
    forced = run_sweep(base, [30], **{**kw, "seeds": 0}, force=True)
    assert forced["runs_done"] == 1


SWEEP_CALLS: list[float] = []


def limit_62_task(spec: SimulationSpec) -> TaskOutput:
    """Stand-in run passing up to 62 km/h; asks for a stop during its third call."""
    from lmpcc import interrupt

    SWEEP_CALLS.append(spec.speed_kmh)
    if len(SWEEP_CALLS) == 3:
        interrupt.request()
    ok = spec.speed_kmh <= 62
    return TaskOutput({"speed_kmh": spec.speed_kmh, "passed": ok, "status": "completed",
                       "x_first": None if ok else 120.0})


def test_interrupted_bisection_resumes_from_the_runs_it_has(tmp_path):
    from lmpcc import interrupt
    from lmpcc.study.sweep import run_sweep

    SWEEP_CALLS.clear()
    kw = dict(bisect=True, resolution=1.0, jobs=1, out=tmp_path, progress=False, task=limit_62_task)
    with interrupt.stop_on_signals():
        part = run_sweep(SimulationSpec(), [50, 60, 70, 80], **kw)
    assert part["complete"] is False and part["runs_done"] == 2  # the third run was stopped: not kept
    assert [m["speed_kmh"] for m in part["runs_incomplete"]] == [70, 80]
    assert json.loads((tmp_path / "summary.json").read_text())["complete"] is False
    with interrupt.stop_on_signals():
        full = run_sweep(SimulationSpec(), [50, 60, 70, 80], **kw)
    assert full["complete"] is True and full["results"][0]["limit_kmh"] == 62
    assert full["runs_cached"] == 2
    # every speed ran once, apart from the one that was stopped mid-run (70 km/h)
    assert SWEEP_CALLS.count(70) == 2 and len(SWEEP_CALLS) == len(set(SWEEP_CALLS)) + 1


@dataclasses.dataclass(frozen=True)
class WithModel:
    model: str

    def cache_inputs(self):
        from lmpcc.io import content_digest

        return {"model": content_digest(self.model)}


def test_cache_inputs_put_file_content_into_the_key(tmp_path):
    d = tmp_path / "model"
    d.mkdir()
    (d / "model.json").write_text("{}")
    spec = WithModel(str(d))
    k1 = spec_key(spec)
    assert spec_key(WithModel(str(d))) == k1
    (d / "model.json").write_text('{"retrained": true}')
    assert spec_key(spec) != k1  # same path, new content: a new run
