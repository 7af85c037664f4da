"""A controller built for one run and reset for the next drives the closed loop a new one would, bit for bit
(:mod:`lmpcc.simulation.controller_pool`), and the pool lends it to one run at a time."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from lmpcc.simulation import SimulationSpec, simulate_run
from lmpcc.simulation.controller_pool import ControllerPool, POOL, structure_key

COLUMNS = ("cmd_delta", "cmd_fx_front", "cmd_fx_rear", "true_X", "true_Y", "true_psi", "true_vx", "true_vy", "true_r")


def _same_loop(a, b) -> None:
    assert len(a) == len(b)
    for c in COLUMNS:
        assert np.array_equal(a[c].to_numpy(float), b[c].to_numpy(float)), c
    assert list(a["status"]) == list(b["status"])


@pytest.mark.parametrize("solver", ["rti", "ipopt"])
def test_a_reused_controller_drives_the_closed_loop_of_a_new_one(solver):
    POOL.clear()
    first = SimulationSpec(scenario="dlc-ca", speed_kmh=60, solver=solver, t_max=2.0, codegen=False)
    second = SimulationSpec(scenario="dlc-ca", speed_kmh=66, solver=solver, t_max=2.0, seed=1, codegen=False)
    builds = POOL.builds
    simulate_run(first, progress=False)
    reused = simulate_run(second, progress=False)
    assert POOL.builds == builds + 1, "the second run built its controller again"
    fresh = simulate_run(second, progress=False, reuse=False)
    assert POOL.builds == builds + 2 and len(POOL) == 1  # the fresh one is not kept
    _same_loop(reused.result.log, fresh.result.log)


def test_another_structure_is_another_controller():
    from lmpcc.simulation import make_plant, mpcc_params

    plant = make_plant("highfidelity")
    keys = {structure_key("mpcc", plant, mpcc_params(0.05, "rti", plant, n, False)) for n in (0, 3)}
    keys.add(structure_key("mpcc", plant, mpcc_params(0.05, "ipopt", plant, 3, False)))
    keys.add(structure_key("oracle", plant, mpcc_params(0.05, "ipopt", plant, 3, False)))
    assert len(keys) == 4
    # the sensors' seed is no part of a structure, the road's friction (the oracle's physics) is
    oracle = [structure_key("oracle", make_plant("highfidelity", seed=k, mu=mu), mpcc_params(0.05, "rti", plant))
              for k, mu in ((0, None), (5, None), (0, 0.8))]
    assert oracle[0] == oracle[1] != oracle[2]
    assert structure_key("pursuit", plant, None) is None
    assert structure_key("lmpcc", plant, mpcc_params(0.05, "rti", plant), model=object()) is None


def test_the_pool_lends_a_controller_to_one_run_at_a_time():
    pool = ControllerPool(max_structures=2)
    made = []

    def build():
        made.append(object())
        return made[-1]

    with pool.lease("a", build) as one, pool.lease("a", build) as two:
        assert one is not two  # both in use: a second one is built
    with pool.lease("a", build) as again:
        assert again in (one, two) and len(made) == 2
    with pytest.raises(RuntimeError), pool.lease("b", build):
        raise RuntimeError("a run that raised")
    assert len(pool) == 2 and len(made) == 3  # the failed run's controller is not given back
    for key in ("c", "d"):
        with pool.lease(key, build) as fresh:
            assert fresh is made[-1]  # a new structure: built, not taken from the pool
    assert len(pool) == 2 and len(made) == 5  # "a" (least recently used) was dropped
    with pool.lease(None, build) as unpooled:
        assert unpooled is made[-1]  # no key: always built
    assert len(pool) == 2 and len(made) == 6

    seen = []

    def run():
        with pool.lease("d", build) as c:
            seen.append(c)

    threads = [threading.Thread(target=run) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(seen) == 4
