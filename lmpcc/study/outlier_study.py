"""How the learned means of the GP and the STP degrade as the bearings' outliers grow (``lmpcc outlier-study``).

For each outlier rate p, the bearing channels of every log (``meas_fy_front``, ``meas_fy_rear``) are drawn
again from the plant's truth, reproducibly (``seed``, the rate and the run)::

    F_y,meas = F_y,true + sigma n + o,    o = +-U(outlier_min, outlier_max) sigma with probability p

with sigma and the outlier magnitudes of the logs' sensor settings (default 150 N, 5-15 sigma), so p = 0
gives Gaussian bearings and every rate sees the same trajectories; only simulated logs (with ``true_*``
columns) can be used. Then each model of ``models`` (default ``gp stp``) and each likelihood family of
``likelihoods`` (default none; a GP prior with that likelihood under Laplace inference, i.e. ``lmpcc train
--model stp --likelihood NAME``, so the families differ only in the likelihood) is trained on the training runs
and scored against the **true** mismatch at the state estimate on the test runs
(:func:`lmpcc.learn.evaluation.evaluate`). A family that repeats a model (``student-t`` is ``stp``)
is trained once, under the model's label. Everything else (features, state estimate, the dr definition) is the
pipeline's default.

Output of ``lmpcc outlier-study`` in its ``--out``: ``outliers.png`` (:func:`plot`) (true-mismatch RMS against the outlier rate per channel, one line
per model or family, the nominal model's RMS dashed), a table on stdout (a row per rate and variant), and
``summary.json``: ``command``, ``logs``, ``split``, ``rates`` [fraction], ``models``, ``likelihoods``,
``variants`` (``label``, ``model``, ``likelihood`` of each curve), ``channels``, ``seed``, ``n_dict``,
``max_iter``, ``init``, ``results``: per rate and variant ``rate``, ``label``, ``model``, ``likelihood``,
``channels.<name>`` (the metrics of ``evaluate-models``: ``rmse_true``, ``rms_nominal_true``,
``reduction_true_pct``, ``rmse``, ``mpld``, ``coverage_2sigma``, ``fit``, ...); ``rise``: per variant label and
channel the true-mismatch RMS at the highest rate minus the one at the lowest; ``files``; ``wall_time`` [s]. The
folder is replaced as a whole and must be new, empty or an earlier ``outlier-study``'s
(:class:`lmpcc.output_folder.OutputFolder`).
"""


from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lmpcc.data.dataset import PAPER_TEST_RUNS, PAPER_TRAIN_RUNS, MismatchDataset
from lmpcc.data.log import RunLog
from lmpcc.data.targets import TARGET_NAMES, TargetOptions
from lmpcc.learn.evaluation import evaluate
from lmpcc.learn.spec import LIKELIHOODS, MODEL_KINDS, TrainSpec
from lmpcc.learn.training import train
from lmpcc.vehicle.params import VehicleParams

__all__ = ["format_table", "inject_bearing_outliers", "outlier_study", "parse_rates", "plot", "study_variants"]

_BEARINGS = ("fy_front", "fy_rear")


def inject_bearing_outliers(log: RunLog, rate: float, seed: int, run: int = 0) -> RunLog:
    """A copy of ``log`` with its bearing channels drawn again from the truth at outlier ``rate`` (module
    docstring); sigma and magnitudes from the log's sensor metadata (default 150 N, 5-15 sigma)."""
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"outlier rate = {rate!r} is invalid: allowed [0, 1)")
    frame = log.frame.copy()
    sensors = (log.metadata or {}).get("sensors") or {}
    rng = np.random.default_rng([int(seed), int(round(rate * 1e6)), int(run)])
    for ch in _BEARINGS:
        truth = frame.get(f"true_{ch}")
        if truth is None or not np.isfinite(truth.to_numpy(dtype=float)).any():
            raise ValueError(
                f"outlier-study: the log has no plant truth for {ch} (true_{ch}); only simulated logs can be used"
            )
        cfg = sensors.get(ch) or {}
        sigma = float(cfg.get("sigma", 150.0))
        lo, hi = float(cfg.get("outlier_min", 5.0)), float(cfg.get("outlier_max", 15.0))
        n = len(frame)
        e = sigma * rng.standard_normal(n)
        hit = rng.random(n) < rate
        e[hit] += rng.choice([-1.0, 1.0], int(hit.sum())) * rng.uniform(lo, hi, int(hit.sum())) * sigma
        frame[f"meas_{ch}"] = truth.to_numpy(dtype=float) + e
    meta = dict(log.metadata or {})
    meta["bearing_outlier_rate"] = rate
    return RunLog(frame=frame, metadata=meta)


def study_variants(models: Sequence[str], likelihoods: Sequence[str] = ()) -> list[dict[str, Any]]:
    """The curves of the study: ``{"label", "model", "likelihood"}`` per model of ``models`` (label: the model)
    and per family of ``likelihoods`` (label: the family; a Laplace GP, ``model="stp"``, with that likelihood),
    a family that repeats a model's (model, likelihood) pair left out. Raises ``ValueError`` for unknown names."""
    out: list[dict[str, Any]] = []
    seen: set[tuple[str, Any]] = set()
    entries = [(k, k, None) for k in models] + [(lik, "stp", lik) for lik in likelihoods]
    for label, kind, lik in entries:
        if lik is not None and lik not in LIKELIHOODS:
            raise ValueError(f"outlier-study: likelihood = {lik!r} is invalid: allowed {', '.join(LIKELIHOODS)}")
        resolved = TrainSpec(model=kind, likelihood=lik).likelihood
        if (kind, resolved) in seen:
            continue
        seen.add((kind, resolved))
        out.append({"label": label, "model": kind, "likelihood": resolved})
    return out


def outlier_study(
    logs: Sequence[RunLog],
    sources: Sequence[str],
    *,
    rates: Sequence[float] = (0.0, 0.05, 0.10, 0.20),
    models: Sequence[str] = ("gp", "stp"),
    likelihoods: Sequence[str] = (),
    channels: Sequence[str] = TARGET_NAMES,
    seed: int = 0,
    n_dict: int = 300,
    max_iter: int = 100,
    init: str = "default",
    params: VehicleParams | None = None,
    log: Any = print,
) -> dict[str, Any]:
    """The study over ``rates`` x (``models`` + ``likelihoods``, :func:`study_variants`) (module docstring);
    returns the summary without file paths."""
    params = VehicleParams() if params is None else params
    options = TargetOptions()
    variants = study_variants(models, likelihoods)
    results = []
    for rate in rates:
        noisy = [inject_bearing_outliers(lg, rate, seed, i) for i, lg in enumerate(logs)]
        ds = MismatchDataset.from_logs(noisy, params, options=options, sources=list(sources))
        train_set, test_set = ds.select_runs(PAPER_TRAIN_RUNS), ds.select_runs(PAPER_TEST_RUNS)
        for var in variants:
            spec = TrainSpec(model=var["model"], likelihood=var["likelihood"], n_dict=n_dict, max_iter=max_iter,
                             seed=seed, init=init, channels=tuple(channels))
            model = train(train_set, spec, params, options, log=lambda *_: None)
            metrics = evaluate(model, test_set)
            results.append({"rate": rate, **var, "channels": metrics})
            log(f"  rate {100 * rate:4.0f} %  {var['label']:12s}  " + "  ".join(
                f"{c} {metrics[c]['rmse_true']:.4g} ({metrics[c]['reduction_true_pct']:+.0f} %)" for c in metrics
            ))
    rise: dict[str, dict[str, float]] = {}
    lo, hi = min(rates), max(rates)
    for var in variants:
        first = next(r for r in results if r["label"] == var["label"] and r["rate"] == lo)
        last = next(r for r in results if r["label"] == var["label"] and r["rate"] == hi)
        rise[var["label"]] = {c: last["channels"][c]["rmse_true"] - first["channels"][c]["rmse_true"]
                              for c in first["channels"]}
    return {"rates": list(rates), "models": list(models), "likelihoods": list(likelihoods), "variants": variants,
            "channels": list(channels), "seed": seed, "n_dict": n_dict, "max_iter": max_iter, "init": init,
            "split": "paper", "results": results, "rise": rise}


def plot(summary: dict[str, Any], path: Path) -> Path:
    """RMS of the true mismatch against the outlier rate, per channel; a line per model, nominal dashed."""
    from lmpcc.plotting import new_figure, save_figure

    colours = {"gp": "tab:orange", "stp": "tab:blue", "tp": "tab:green", "sgpr": "tab:red", "svgp-t": "tab:purple",
               "gaussian": "tab:brown", "student-t": "tab:cyan", "logistic": "tab:olive", "contaminated": "tab:pink"}
    chans = [c for c in TARGET_NAMES if c in summary["results"][0]["channels"]]
    fig, axes = new_figure(1, len(chans), width=4.2, height=3.4)
    axes = np.atleast_1d(axes)
    rates = np.array(summary["rates"]) * 100
    for ax, c in zip(axes, chans):
        scale, unit = (1.0, "N") if c != "dr" else (1e3, "mrad/s")
        nominal = None
        for var in summary["variants"]:
            label = var["label"]
            rows = [r for r in summary["results"] if r["label"] == label]
            y = [r["channels"][c]["rmse_true"] * scale for r in rows]
            nominal = [r["channels"][c]["rms_nominal_true"] * scale for r in rows]
            model_row = label in MODEL_KINDS  # thick squares, so that a family drawn on top stays visible
            name = label.upper() if model_row else f"{label} (Laplace)"
            ax.plot(rates, y, "s-" if model_row else "o-", lw=3.0 if model_row else 1.5, ms=7 if model_row else 5,
                    color=colours.get(label, None), label=name)
        if nominal is not None:
            ax.plot(rates, nominal, "--", color="0.4", label="nominal model")
        ax.set_xlabel("bearing outlier rate [%]")
        ax.set_ylabel(f"RMS of true mismatch [{unit}]")
        ax.set_title(c)
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    return save_figure(fig, path)


def format_table(summary: dict[str, Any]) -> str:
    """A row per rate and variant: each channel's true-mismatch RMS and its reduction."""
    chans = [c for c in TARGET_NAMES if c in summary["results"][0]["channels"]]
    head = f"{'rate':>6s} {'model':>12s} | " + " | ".join(f"{c + ' true RMS (red.)':>26s}" for c in chans)
    lines = [head, "-" * len(head)]
    for r in summary["results"]:
        cells = []
        for c in chans:
            m = r["channels"][c]
            cells.append(f"{m['rmse_true']:14.4g} ({m['reduction_true_pct']:+6.1f} %)")
        lines.append(f"{100 * r['rate']:5.0f}% {r['label']:>12s} | " + " | ".join(f"{x:>26s}" for x in cells))
    return "\n".join(lines)


def parse_rates(text: str) -> list[float]:
    """``--rates`` (percentages, ``"0,5,10,20"``) as sorted fractions in [0, 1)."""
    try:
        rates = sorted({float(p) / 100.0 for p in text.split(",") if p.strip()})
    except ValueError:
        raise ValueError(f"--rates = {text!r} is invalid: expected comma-separated percentages, e.g. 0,5,10,20") from None
    if not rates or min(rates) < 0 or max(rates) >= 1:
        raise ValueError(f"--rates = {text!r} is invalid: percentages in [0, 100)")
    return rates
