"""Options several commands share, and their conversion to the library's values.

The closed-loop options (``--sensors``, ``--sensor``, ``--estimator``, ``--vehicle``, ``--mu``, ``--solver``, ...)
of ``simulate``, ``sweep`` and ``collect``; the L-MPCC's ``--model``, ``--export`` and ``--variance``; the run-log
options (``--logs``, ``--split``, ``--signals``) of ``train`` and ``evaluate-models``.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lmpcc.data.dataset import SIGNAL_SOURCES
from lmpcc.learn.logs import SPLITS
from lmpcc.simulation.spec import SOLVER_CHOICES

__all__ = [
    "add_log_arguments",
    "add_model_arguments",
    "add_plant_and_solver_arguments",
    "add_sensor_arguments",
    "add_vehicle_argument",
    "arg_type",
    "sensors_from_args",
    "vehicle_from_args",
]


def add_sensor_arguments(p: argparse.ArgumentParser) -> None:
    """``--sensors FILE``, ``--sensor CHANNEL.FIELD=VALUE`` and ``--estimator``, shared by the commands that
    run the closed loop."""
    from lmpcc.estimation import ESTIMATORS

    p.add_argument(
        "--sensors",
        type=Path,
        default=None,
        metavar="FILE",
        help="sensor settings (TOML/YAML/JSON: a table per channel, e.g. [fy_front] outlier_prob = 0.1; "
        "channels not given keep the test-vehicle defaults of lmpcc.sim.sensors)",
    )
    p.add_argument(
        "--sensor",
        action="append",
        default=[],
        metavar="CHANNEL.FIELD=VALUE",
        help="override one sensor setting, e.g. --sensor vy.sigma=0.02 --sensor r.outlier_prob=0 "
        "(fields: sigma, bias, outlier_prob, outlier_min, outlier_max, correlation_time [s]); repeatable",
    )
    p.add_argument(
        "--estimator",
        choices=ESTIMATORS,
        default="kf",
        help="state the controller gets: kf (kinematic Kalman filter on the sensors, default), "
        "ideal (the plant's true v_x, v_y, r: the paper's idealisation), raw (sensor channels as they are)",
    )


def sensors_from_args(args: argparse.Namespace) -> Any:
    """The :class:`SensorParams` that ``--sensors`` / ``--sensor`` describe (None when neither is given)."""
    from lmpcc.sim.sensors import SensorParams, load_sensor_params, with_overrides

    if getattr(args, "sensors", None) is None and not getattr(args, "sensor", None):
        return None
    base = load_sensor_params(args.sensors) if args.sensors is not None else SensorParams()
    return with_overrides(base, args.sensor)


def vehicle_from_args(args: argparse.Namespace) -> Any:
    """``--vehicle`` for a :class:`SimulationSpec`: None, a preset name as given, or a file read into
    :class:`VehicleParams` (so the run's cache key holds the parameters, not the path)."""
    from lmpcc.sim.vehicles import VEHICLES, resolve_vehicle

    value = getattr(args, "vehicle", None)
    if value is None or value in VEHICLES:
        return value
    return resolve_vehicle(value, "--vehicle")


def add_vehicle_argument(p: argparse.ArgumentParser) -> None:
    """``--vehicle NAME|FILE``: the car of the closed loop (plant and every controller's nominal model)."""
    from lmpcc.sim.vehicles import VEHICLES

    p.add_argument(
        "--vehicle",
        default=None,
        metavar="NAME|FILE",
        help=f"the car: {', '.join(VEHICLES)} or a vehicle file (TOML/YAML/JSON); default the plant's own "
        "(highfidelity: sedan, commonroad: bmw320i). The same car on both plants gives the same nominal model",
    )


def add_plant_and_solver_arguments(p: argparse.ArgumentParser) -> None:
    """``--vehicle``, ``--mu``, ``--solver``, ``--detection-range`` and the sensor options, shared by
    ``simulate``, ``sweep`` and ``collect``."""
    add_sensor_arguments(p)
    add_vehicle_argument(p)
    p.add_argument("--mu", type=float, default=None, help="plant tyre-road friction (default: the plant's)")
    p.add_argument(
        "--solver",
        choices=SOLVER_CHOICES,
        default="ipopt",
        help="MPCC solver: ipopt (reference), rti (adaptive real-time iteration), sqp, fatrop",
    )
    codegen = p.add_mutually_exclusive_group()
    codegen.add_argument(
        "--codegen",
        dest="codegen",
        action="store_const",
        const=True,
        default="auto",
        help="evaluate the MPCC's NLP derivatives as compiled C: the same closed loop, faster solves. The "
        "default for rti and sqp when a C compiler is found (else the interpreter after a warning); for ipopt "
        "only with this flag, since its whole-NLP Hessian compiles for minutes. The first build of an NLP "
        "structure compiles, later ones load the cache ($LMPCC_CODEGEN_CACHE, default ~/.cache/lmpcc/codegen). "
        "--codegen without a compiler is an error",
    )
    codegen.add_argument(
        "--no-codegen",
        dest="codegen",
        action="store_const",
        const=False,
        help="evaluate the NLP derivatives in CasADi's interpreter (no compiler needed; slower solves)",
    )
    p.add_argument(
        "--time-budget",
        type=float,
        default=None,
        metavar="MS",
        help="rti: wall-time budget per MPCC solve [ms]: no SQP iteration predicted to end after it is started "
        "and the next step continues from the iterate (a hard real-time bound; results then depend on the "
        "machine's speed; default: none)",
    )
    p.add_argument(
        "--max-failures",
        type=int,
        default=None,
        metavar="N",
        help="failed MPCC solves in a row before the controller gives up and the run ends (default 5); "
        "the shifted previous plan drives in between",
    )
    p.add_argument(
        "--detection-range",
        type=float,
        default=None,
        help="dlc-ca: obstacles become known within this distance of the car's front [m] "
        "(default: the scenario's 15 m; a large value makes them known from the start)",
    )


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """``--model`` and ``--export`` of the L-MPCC, shared by ``simulate`` and ``sweep``."""
    from lmpcc.control.learned import EXPORT_CHOICES

    p.add_argument(
        "--model",
        type=Path,
        default=None,
        help="lmpcc: trained model directory (lmpcc train --out); exact GP -> L-MPCC+GP, stp -> L-MPCC+STP",
    )
    p.add_argument(
        "--export",
        choices=EXPORT_CHOICES,
        default="linearised",
        help="lmpcc: learned terms in the NLP, linearised (real time, default) or closed_form (exact); "
        "callback is refused with the reason",
    )
    from lmpcc.control.learned import VARIANCE_MODES

    p.add_argument(
        "--variance",
        choices=VARIANCE_MODES,
        default="latent",
        help="lmpcc: variance for the propagated-variance cost: latent sigma_f^2 (default), calibrated (latent + "
        "the plant's share of the noise: covers the true mismatch, docs/fitting.md), capped (+ Student-t noise "
        "with nu >= 4), observed (as trained) or none (no variance cost)",
    )


def arg_type(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """``parse`` for argparse: its own message reaches the user (not "invalid parse_speeds value")."""

    def wrapped(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    wrapped.__name__ = parse.__name__
    return wrapped


def add_log_arguments(p: argparse.ArgumentParser) -> None:
    """``--logs``, ``--split`` and ``--signals``: the run logs a model is trained or tested on."""
    p.add_argument("--logs", nargs="+", required=True, metavar="PATH",
                   help="run logs (Parquet, lmpcc.data.log schema) or directories searched for *.parquet")
    p.add_argument("--split", choices=SPLITS, default="all",
                   help="'all' uses every log; 'paper' keeps the paper's runs (train: DLC 55/80 + DLC-CA 55 km/h, "
                        "test: DLC 60 + DLC-CA 60 km/h) by the logs' scenario and speed metadata")
    p.add_argument("--signals", choices=SIGNAL_SOURCES, default="measured",
                   help="'measured': targets and features from the meas_* columns (what the controller sees); "
                        "'true': from the simulated plant's true_* columns (the noise-free mismatch)")
