"""Benchmark: the paper's STP (LaplaceGP + Student-t) against GPy's Laplace Student-t, and the scaling models.

Not part of the test run (needs GPy, takes minutes). Run from the repository root::

    PYTHONPATH=. .venv/bin/python benchmarks/models.py --out runs/bench_models
    PYTHONPATH=. .venv/bin/python benchmarks/models.py --n 500 1000 --skip-gpy-above 1000   # GPy n=1000: ~15 min

Data: a fixed smooth function of 5 inputs drawn from a Matern 5/2 ARD Gaussian process (random Fourier
features, 4000 frequencies from the kernel's spectral density, a multivariate t with 5 degrees of freedom;
lengthscales 1, 1.5, 2, 3, 5, signal variance 1) on x ~ U[-1, 1]^5; targets add N(0, 0.05^2) noise
and, on 5 % of the points, an outlier of +-(1 to 4). Test RMSE is against the noise-free function on 2000
fresh points. Targets are standardised the same way for both libraries; both use Matern 5/2 ARD, a
Student-t likelihood with nu = 4 and sigma^2 = 0.1 (standardised units) at the start, all hyperparameters
(nu included) trained: lmpcc by ``lmpcc.models.fit(model, "lbfgs", max_iter=100)``, GPy by
``optimize(max_iters=100)`` (L-BFGS-B).

Threads are pinned to one (OPENBLAS_NUM_THREADS, OMP_NUM_THREADS, torch.set_num_threads) before numpy,
torch or GPy are imported: on two shared cores, multi-threaded BLAS made GPy 4-6x slower.

``summary.json`` (in ``--out``) keys:
    config                 the command-line settings
    stp_vs_gpy[]           per n: n, stp_time_s, stp_rmse, stp_iterations, stp_evaluations, stp_converged,
                           stp_nu, stp_cpu_s, gpy_time_s, gpy_cpu_s, gpy_rmse (null when skipped), speedup
                           (gpy/stp wall time, same iteration budget), speedup_cpu (the same in process CPU
                           time: on shared cores the steadier number), rmse_ratio (stp/gpy), and the time to
                           GPy's accuracy:
                           stp_iterations_to_gpy_rmse (smallest L-BFGS budget k of --accuracy-budgets whose
                           fit reaches a test RMSE <= GPy's), stp_time_to_gpy_rmse_s (that fit's time, from
                           model construction to the end of fit(max_iter=k); each budget is a fresh fit),
                           speedup_to_gpy_rmse (GPy total time / that time), speedup_to_gpy_rmse_cpu,
                           accuracy_path[] ({max_iter, time_s, rmse} of every budget tried)
    stp_large[]            per n of --large-n: n, max_iter, time_s, rmse, iterations, evaluations, converged,
                           time_per_evaluation_s
    latency                (largest --n model, else the first --large-n one) model_n, predict_1_s, predict_1000_s, posterior_1_s, posterior_1000_s (medians),
                           max_abs_mean_diff, max_abs_var_diff (predict vs Posterior at the 1000 points)
    sparse_student_t       n, num_inducing, epochs, batch_size, time_s (construction + training),
                           train_time_s, rmse, nu, converged, message
    gaussian_svgp          the same for a Gaussian-likelihood SVGP on the same data (reference for robustness)
    threads                n, max_iter, repeats, threads1_wall_s, threads1_cpu_s, threads2_wall_s, threads2_cpu_s,
                           cpu_ratio_2_over_1, wall_ratio_2_over_1 (--threads-n: the small-fit thread choice)
    targets                {"speedup_min": 20, "speedup_to_gpy_rmse_min": 100, "sparse_time_max_s": 120}
"""

from __future__ import annotations

import os
import sys

# benchmarks/lmpcc.py is named like the package: keep this folder off the import path
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.dirname(os.path.abspath(__file__))]

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np
import torch

torch.set_num_threads(1)

from lmpcc.io import write_json
from lmpcc.models import default_kernel, SVGP, LaplaceGP, SparseStudentT, StudentTLikelihood, fit, train_minibatch

D = 5
LENGTHSCALES = np.array([1.0, 1.5, 2.0, 3.0, 5.0])
NOISE_SD = 0.05
OUTLIER_FRAC = 0.05


class TrueFunction:
    """A fixed draw from GP(0, Matern 5/2 ARD) by random Fourier features (Bochner)."""

    def __init__(self, features: int = 4000, seed: int = 12345) -> None:
        rng = np.random.default_rng(seed)
        # spectral density of Matern nu=5/2: omega = z / (l sqrt(chi2_5 / 5)) with z ~ N(0, I)
        z = rng.standard_normal((features, D))
        g = rng.chisquare(5.0, size=(features, 1)) / 5.0
        self.omega = z / np.sqrt(g) / LENGTHSCALES
        self.phase = rng.uniform(0, 2 * np.pi, features)
        self.weights = rng.standard_normal(features) * math.sqrt(2.0 / features)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        out = np.empty(x.shape[0])
        for i in range(0, x.shape[0], 5000):
            out[i:i + 5000] = np.cos(x[i:i + 5000] @ self.omega.T + self.phase) @ self.weights
        return out


def make_data(f: TrueFunction, n: int, seed: int):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, D))
    y = f(x) + NOISE_SD * rng.standard_normal(n)
    out = rng.random(n) < OUTLIER_FRAC
    y[out] += rng.choice([-1.0, 1.0], int(out.sum())) * rng.uniform(1.0, 4.0, int(out.sum()))
    return x, y


def rmse(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def fit_stp(x, y, xt, ft, max_iter: int):
    # gpytorch imports sympy lazily on the first kernel construction (~0.5 s, once per process); keep that
    # import outside the timer, as GPy's own import is for the baseline
    default_kernel(x.shape[1])
    t0 = time.perf_counter()
    c0 = time.process_time()
    model = LaplaceGP(torch.from_numpy(x), torch.from_numpy(y),
                      likelihood=StudentTLikelihood(deg_free=4.0, noise=0.1), transform="standardize")
    rec = fit(model, optimizer="lbfgs", max_iter=max_iter, progress=False)
    elapsed = time.perf_counter() - t0
    cpu = time.process_time() - c0
    model.eval()
    pred = model.predict(torch.from_numpy(xt)).mean.numpy()
    return model, {"time_s": elapsed, "cpu_s": cpu, "rmse": rmse(pred, ft), "iterations": rec.iterations,
                   "evaluations": rec.evaluations, "converged": rec.converged,
                   "nu": float(model.likelihood.deg_free.detach().reshape(())), "lml": rec.best_value,
                   "time_per_evaluation_s": elapsed / max(rec.evaluations, 1)}


def threads_comparison(n: int, max_iter: int, seed: int, repeats: int = 2) -> dict:
    """A small 1-D STP fit on one torch thread (``fit``'s default for small n) and on two, same run.

    sin(3x) on U[-2, 2] with N(0, 0.1^2) noise and 5 % outliers of +-(1 to 4); each setting is timed
    ``repeats`` times alternately (the machine is shared) and the medians of wall and process CPU time kept.
    """
    rng = np.random.default_rng(seed)
    x = rng.uniform(-2, 2, size=(n, 1))
    y = np.sin(3 * x[:, 0]) + 0.1 * rng.standard_normal(n)
    k = rng.random(n) < 0.05
    y[k] += rng.choice([-1, 1], k.sum()) * rng.uniform(1, 4, k.sum())
    default_kernel(1)
    times: dict[int, list[tuple[float, float]]] = {1: [], 2: []}
    for _ in range(repeats):
        for threads in (1, 2):
            model = LaplaceGP(torch.from_numpy(x), torch.from_numpy(y),
                              likelihood=StudentTLikelihood(deg_free=4.0, noise=0.1), transform="standardize")
            t0, c0 = time.perf_counter(), time.process_time()
            fit(model, optimizer="lbfgs", max_iter=max_iter, progress=False, threads=threads)
            times[threads].append((time.perf_counter() - t0, time.process_time() - c0))
    out = {"n": n, "max_iter": max_iter, "repeats": repeats}
    for threads, vals in times.items():
        out[f"threads{threads}_wall_s"] = float(np.median([v[0] for v in vals]))
        out[f"threads{threads}_cpu_s"] = float(np.median([v[1] for v in vals]))
    out["cpu_ratio_2_over_1"] = out["threads2_cpu_s"] / out["threads1_cpu_s"]
    out["wall_ratio_2_over_1"] = out["threads2_wall_s"] / out["threads1_wall_s"]
    return out


def time_to_rmse(x, y, xt, ft, target: float, budgets) -> dict:
    """Smallest L-BFGS budget k whose fresh fit reaches test RMSE <= target, and its fit time.

    Each budget is a complete, independent fit (construction + ``fit(max_iter=k)``), timed like
    :func:`fit_stp`; L-BFGS is deterministic, so budget k follows the first k iterations of the full run.
    """
    path = []
    for k in budgets:
        _, r = fit_stp(x, y, xt, ft, int(k))
        path.append({"max_iter": int(k), "time_s": r["time_s"], "cpu_s": r["cpu_s"], "rmse": r["rmse"],
                     "iterations": r["iterations"]})
        if r["rmse"] <= target:
            return {"iterations_to_gpy_rmse": int(k), "time_to_gpy_rmse_s": r["time_s"],
                    "cpu_to_gpy_rmse_s": r["cpu_s"], "accuracy_path": path}
    return {"iterations_to_gpy_rmse": None, "time_to_gpy_rmse_s": None, "cpu_to_gpy_rmse_s": None,
            "accuracy_path": path}


def fit_gpy(x, y, xt, ft, max_iters: int = 100):
    import GPy

    ym, ys = y.mean(), y.std(ddof=1)
    t0 = time.perf_counter()
    c0 = time.process_time()
    kern = GPy.kern.Matern52(D, ARD=True)
    lik = GPy.likelihoods.StudentT(deg_free=4.0, sigma2=0.1)
    m = GPy.core.GP(x, ((y - ym) / ys)[:, None], kernel=kern, likelihood=lik,
                    inference_method=GPy.inference.latent_function_inference.Laplace())
    m.optimize(max_iters=max_iters)
    elapsed = time.perf_counter() - t0
    cpu = time.process_time() - c0
    print(f"GPy fit: {elapsed:.1f} s", flush=True)
    mu = m.predict_noiseless(xt)[0][:, 0] if hasattr(m, "predict_noiseless") else m._raw_predict(xt)[0][:, 0]
    return {"time_s": elapsed, "cpu_s": cpu, "rmse": rmse(ym + ys * mu, ft),
            "nu": float(np.asarray(lik.deg_free).reshape(-1)[0])}


def median_time(fn, reps: int) -> float:
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def latency(model, xt) -> dict:
    post = model.posterior()
    x1 = torch.from_numpy(xt[:1])
    xk = torch.from_numpy(xt[:1000])
    out = {"model_n": model.num_data}
    out["predict_1_s"] = median_time(lambda: model.predict(x1), 50)
    out["predict_1000_s"] = median_time(lambda: model.predict(xk), 5)
    out["posterior_1_s"] = median_time(lambda: (post.mean(xt[:1]), post.variance(xt[:1], observed=True)), 50)
    out["posterior_1000_s"] = median_time(lambda: (post.mean(xt[:1000]), post.variance(xt[:1000], observed=True)), 5)
    p = model.predict(xk)
    out["max_abs_mean_diff"] = float(np.abs(post.mean(xt[:1000]) - p.mean.numpy()).max())
    out["max_abs_var_diff"] = float(np.abs(post.variance(xt[:1000], observed=True) - p.observed_variance.numpy()).max())
    return out


def fit_sparse(cls, x, y, xt, ft, M: int, epochs: int, batch: int, max_time: float) -> dict:
    t0 = time.perf_counter()
    kw = {"likelihood": StudentTLikelihood(deg_free=4.0, noise=0.1)} if cls is SparseStudentT else {}
    model = cls(torch.from_numpy(x), torch.from_numpy(y), transform="standardize", num_inducing=M, **kw)
    t1 = time.perf_counter()
    rec = train_minibatch(model, epochs=epochs, batch_size=batch, lr=0.02, max_time=max_time, patience=4)
    elapsed = time.perf_counter() - t0
    model.eval()
    pred = model.predict(torch.from_numpy(xt)).mean.numpy()
    nu = getattr(model.likelihood, "deg_free", None)
    return {"n": len(y), "num_inducing": M, "epochs": rec.iterations, "batch_size": batch, "time_s": elapsed,
            "setup_time_s": t1 - t0, "train_time_s": rec.time, "rmse": rmse(pred, ft),
            "nu": None if nu is None else float(nu.detach().reshape(())), "converged": rec.converged,
            "message": rec.message, "elbo": rec.best_value}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_models"), help="folder for summary.json")
    ap.add_argument("--n", type=int, nargs="*", default=[500, 1000], help="sizes for STP vs GPy")
    ap.add_argument("--skip-gpy-above", type=int, default=500, help="run GPy only for n <= this (GPy n=1000 ~ 15 min)")
    ap.add_argument("--large-n", type=int, nargs="*", default=[2000, 5000], help="sizes for the STP fit time alone")
    ap.add_argument("--max-iter", type=int, default=100, help="L-BFGS iterations (both libraries)")
    ap.add_argument("--large-max-iter", type=int, nargs="*", default=[100],
                    help="L-BFGS iterations at each --large-n (one value for all, or one per size)")
    ap.add_argument("--sparse-n", type=int, default=50000, help="size for the sparse Student-t model (0 skips)")
    ap.add_argument("--sparse-inducing", type=int, default=200)
    ap.add_argument("--sparse-epochs", type=int, default=20)
    ap.add_argument("--sparse-batch", type=int, default=1000)
    ap.add_argument("--sparse-max-time", type=float, default=100.0, help="training time budget [s]")
    ap.add_argument("--accuracy-budgets", type=int, nargs="*", default=[1, 2, 3, 4, 5, 6, 8, 10, 13, 16, 20, 25, 30,
                                                                             40, 50, 70, 100],
                    help="L-BFGS budgets tried (fresh fits, in order) for the time to GPy's test RMSE")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads-n", type=int, default=150,
                    help="size of the 1-D fit timed on one and on two torch threads (0 skips)")
    args = ap.parse_args(argv)

    f = TrueFunction()
    xt, _ = make_data(f, 2000, seed=10_000 + args.seed)
    ft = f(xt)
    summary: dict = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                     "targets": {"speedup_min": 20, "speedup_to_gpy_rmse_min": 100, "sparse_time_max_s": 120},
                     "stp_vs_gpy": [], "stp_large": []}
    args.out.mkdir(parents=True, exist_ok=True)
    if args.threads_n > 0:
        summary["threads"] = threads_comparison(args.threads_n, args.max_iter, args.seed)
        t = summary["threads"]
        print(f"threads, n={t['n']} 1-D STP: 1 thread {t['threads1_wall_s']:.2f} s (CPU {t['threads1_cpu_s']:.2f} s), "
              f"2 threads {t['threads2_wall_s']:.2f} s (CPU {t['threads2_cpu_s']:.2f} s): CPU ratio "
              f"{t['cpu_ratio_2_over_1']:.1f}x", flush=True)
        write_json(args.out / "summary.json", summary)
    last_model = None
    for n in args.n:
        x, y = make_data(f, n, seed=args.seed + n)
        model, stp = fit_stp(x, y, xt, ft, args.max_iter)
        last_model = model
        row = {"n": n, **{f"stp_{k}": v for k, v in stp.items()}, "gpy_time_s": None, "gpy_rmse": None,
               "speedup": None, "rmse_ratio": None}
        print(f"n={n}: STP {stp['time_s']:.2f} s (CPU {stp['cpu_s']:.2f} s), RMSE {stp['rmse']:.4f} "
              f"({stp['iterations']} it, {stp['evaluations']} evaluations, nu {stp['nu']:.2f})", flush=True)
        if n <= args.skip_gpy_above:
            g = fit_gpy(x, y, xt, ft, args.max_iter)
            row.update(gpy_time_s=g["time_s"], gpy_cpu_s=g["cpu_s"], gpy_rmse=g["rmse"], gpy_nu=g["nu"],
                       speedup=g["time_s"] / stp["time_s"], speedup_cpu=g["cpu_s"] / stp["cpu_s"],
                       rmse_ratio=stp["rmse"] / g["rmse"])
            print(f"n={n}: GPy {g['time_s']:.1f} s (CPU {g['cpu_s']:.1f} s), RMSE {g['rmse']:.4f}; speed-up "
                  f"{row['speedup']:.1f}x (CPU time {row['speedup_cpu']:.1f}x), RMSE ratio {row['rmse_ratio']:.3f}",
                  flush=True)
            acc = time_to_rmse(x, y, xt, ft, g["rmse"], args.accuracy_budgets)
            row.update({f"stp_{k}": v for k, v in acc.items() if k != "accuracy_path"},
                       accuracy_path=acc["accuracy_path"])
            t_acc = acc["time_to_gpy_rmse_s"]
            row["speedup_to_gpy_rmse"] = None if t_acc is None else g["time_s"] / t_acc
            c_acc = acc["cpu_to_gpy_rmse_s"]
            row["speedup_to_gpy_rmse_cpu"] = None if c_acc is None else g["cpu_s"] / c_acc
            at_budget = [p["rmse"] for p in acc["accuracy_path"]]
            if t_acc is None:
                print(f"n={n}: STP did not reach GPy's RMSE within budgets {args.accuracy_budgets} "
                      f"(best {min(at_budget):.4f})", flush=True)
            else:
                print(f"n={n}: STP reaches GPy's RMSE after {acc['iterations_to_gpy_rmse']} iterations in "
                      f"{t_acc:.3f} s (CPU {c_acc:.3f} s): {row['speedup_to_gpy_rmse']:.0f}x GPy's total "
                      f"(CPU time {row['speedup_to_gpy_rmse_cpu']:.0f}x)", flush=True)
        summary["stp_vs_gpy"].append(row)
        write_json(args.out / "summary.json", summary)
    iters = args.large_max_iter * len(args.large_n) if len(args.large_max_iter) == 1 else args.large_max_iter
    if len(iters) != len(args.large_n):
        ap.error("--large-max-iter needs one value or one per --large-n size")
    for n, max_iter in zip(args.large_n, iters):
        x, y = make_data(f, n, seed=args.seed + n)
        model, stp = fit_stp(x, y, xt, ft, max_iter)
        stp["max_iter"] = max_iter
        last_model = model if last_model is None else last_model  # latency on the STP-vs-GPy model if any
        summary["stp_large"].append({"n": n, **stp})
        print(f"n={n}: STP {stp['time_s']:.1f} s ({stp['time_per_evaluation_s']:.2f} s/eval), RMSE {stp['rmse']:.4f}",
              flush=True)
        write_json(args.out / "summary.json", summary)
    if last_model is not None:
        summary["latency"] = latency(last_model, xt)
        print("latency:", json.dumps(summary["latency"]), flush=True)
    if args.sparse_n > 0:
        x, y = make_data(f, args.sparse_n, seed=args.seed + args.sparse_n)
        for key, cls in (("sparse_student_t", SparseStudentT), ("gaussian_svgp", SVGP)):
            summary[key] = fit_sparse(cls, x, y, xt, ft, args.sparse_inducing, args.sparse_epochs,
                                      args.sparse_batch, args.sparse_max_time)
            print(f"{key} n={args.sparse_n}: {summary[key]['time_s']:.1f} s, RMSE {summary[key]['rmse']:.4f}",
                  flush=True)
            write_json(args.out / "summary.json", summary)
    write_json(args.out / "summary.json", summary)
    return summary


if __name__ == "__main__":
    main()
