"""The controller a :class:`~lmpcc.simulation.spec.SimulationSpec` names, set up for its plant and scenario.

Sizing policy: every MPCC gets the plant's nominal parameters and actuator lags; its obstacle slots are
sized to the scenario's obstacles (an unused slot still costs its constraint rows in every solve), and on the
fast path (``rti``) its road-edge slots to what the scenario ever fills (:func:`fast_path_edge_slots`).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lmpcc.simulation.spec import CONTROLLERS, SOLVER_CHOICES

__all__ = ["AUTO_CODEGEN_SOLVERS", "fast_path_edge_slots", "make_controller", "mpcc_params"]

AUTO_CODEGEN_SOLVERS = ("rti", "sqp")
"""The solvers whose derivatives ``codegen="auto"`` compiles (the fast path's stage functions)."""


def mpcc_params(ts: float, solver: str, plant: Any = None, max_obstacles: int | None = None,
                codegen: bool | str = "auto", max_failures: int | None = None,
                solver_options: Mapping[str, Any] | None = None, max_edges: int | None = None) -> Any:
    """The :class:`~lmpcc.control.params.MPCCParams` of an MPCC at sampling time ``ts`` with the solver
    settings ``solver`` (:data:`SOLVER_CHOICES`): the plant's actuator lags, ``max_obstacles`` /
    ``max_edges`` slots (None: the defaults), ``codegen`` (``"auto"`` resolved here, so the parameters say
    what runs: compiled for :data:`AUTO_CODEGEN_SOLVERS` when :func:`lmpcc.control.codegen.resolve` finds
    the compiler), ``max_failures`` and further
    :class:`~lmpcc.control.params.SolverParams` fields ``solver_options`` (unknown ones refused)."""
    import dataclasses

    from lmpcc.control.params import MPCCParams, SolverParams
    from lmpcc.sim.factory import actuator_lags

    if solver not in SOLVER_CHOICES:
        raise ValueError(f"solver = {solver!r} is invalid: allowed {', '.join(map(repr, SOLVER_CHOICES))}")
    steer_lag, fx_lag = actuator_lags(plant)
    allowed = {f.name for f in dataclasses.fields(SolverParams)} - {"name"}
    unknown = sorted(set(solver_options or {}) - allowed)
    if unknown:
        raise ValueError(f"solver_options = {dict(solver_options or {})!r} is invalid: {', '.join(unknown)} "
                         f"not a SolverParams field (allowed: {', '.join(sorted(allowed))})")
    if codegen == "auto" and isinstance(codegen, str):
        from lmpcc.control.codegen import resolve

        # the fast path's stage-wise derivatives compile in seconds; IPOPT's whole-NLP Hessian takes minutes
        # (docs/solvers.md), so "auto" leaves IPOPT interpreted and --codegen asks for it explicitly
        codegen = solver in AUTO_CODEGEN_SOLVERS and resolve(codegen)
    sp: dict[str, Any] = {"codegen": codegen, **dict(solver_options or {})}
    if max_failures is not None:
        sp["max_consecutive_failures"] = int(max_failures)
    extra: dict[str, Any] = {}
    if max_obstacles is not None:
        extra["max_obstacles"] = int(max_obstacles)
    if max_edges is not None:
        extra["max_edges"] = int(max_edges)
    return MPCCParams(
        ts=ts,
        solver=SolverParams.rti(**sp) if solver == "rti" else SolverParams(name=solver, **sp),
        steer_lag=steer_lag,
        fx_lag=fx_lag,
        **extra,
    )


def fast_path_edge_slots(scenario: Any, plant: Any) -> int:
    """Road-edge slots of the fast path's NLP for ``scenario``: the most the road ever fills
    (:func:`lmpcc.control.costs.edge_slots_needed`, at least 1), instead of ``MPCCParams.max_edges`` = 6.
    Slots that are never filled are constant rows that only cost HPIPM time. ``ipopt`` keeps the fixed 6 slots,
    with which the study's cached IPOPT runs were made (an interior point method's iterates see even a
    redundant row through its barrier term)."""
    from lmpcc.control import costs
    from lmpcc.control.params import MPCCParams

    n_max = MPCCParams().max_edges
    edges = tuple(getattr(scenario, "edges", ()) or ())
    return max(1, costs.edge_slots_needed(edges, 0.5 * plant.params.length, n_max))


def make_controller(
    name: str,
    plant: Any,
    *,
    ts: float = 0.05,
    solver: str = "ipopt",
    max_obstacles: int | None = None,
    model: str | Path | Any = None,
    export: str = "linearised",
    variance: str = "latent",
    mean: str = "learned",
    estimator: str | None = None,
    codegen: bool | str = "auto",
    max_failures: int | None = None,
    solver_options: Mapping[str, Any] | None = None,
    max_edges: int | None = None,
) -> Any:
    """The controller ``name`` set up for ``plant`` (its nominal parameters and actuator lags; the oracle
    its physics). ``max_obstacles`` sizes the MPCC's obstacle slots (default ``MPCCParams``'s 2);
    :func:`lmpcc.simulation.runs.simulate` sizes them to the scenario, since every unused slot still costs
    its constraint rows in each solve. ``max_edges`` sizes the road-edge slots (default ``MPCCParams``'s 6);
    ``simulate`` sizes them to the scenario on the fast path (:func:`fast_path_edge_slots`).

    ``lmpcc``: the L-MPCC with the trained ``model`` (a directory or a loaded ``MismatchModel``), built
    by :func:`lmpcc.control.learned.build_lmpcc` with ``export``; the model is checked against
    the plant's nominal parameters (and ``estimator`` when given). ``codegen``: compiled NLP derivatives
    (:attr:`lmpcc.control.params.SolverParams.codegen`); ``max_failures``: failed solves in a row before the
    MPCC gives up (None: the solver default); ``solver_options``: further :class:`SolverParams` fields over
    the solver's defaults (e.g. ``{"sqp_convexify": "regularize"}``: the RTI on CasADi's sqpmethod)."""
    if name == "pursuit":
        from lmpcc.control.pursuit import PursuitController

        return PursuitController(plant.params, ts=ts)

    def params() -> Any:
        return mpcc_params(ts, solver, plant, max_obstacles, codegen, max_failures, solver_options, max_edges)

    if name == "mpcc":
        from lmpcc.control.controller import MPCCController
        from lmpcc.vehicle.single_track import SingleTrack

        return MPCCController(SingleTrack(plant.params, tyre="smooth"), params(), name="mpcc")
    if name == "lmpcc":
        from lmpcc.control.learned import LMPCCOptions, build_lmpcc

        if model is None:
            raise ValueError("controller = 'lmpcc' needs a model (--model DIR, a directory written by lmpcc train)")
        return build_lmpcc(model, plant.params, params(), LMPCCOptions(export=export, variance=variance, mean=mean),
                           estimator=estimator)
    if name == "oracle":
        from lmpcc.control.oracle import oracle_controller

        return oracle_controller(plant, ts=ts, params=params())
    raise ValueError(f"controller = {name!r} is invalid: allowed {', '.join(map(repr, CONTROLLERS))}")
