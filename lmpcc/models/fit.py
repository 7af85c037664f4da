"""Hyperparameter training: maximise ``model.log_marginal_likelihood()`` over the model's parameters.

:func:`fit` minimises the loss ``-log_marginal_likelihood()`` with

- ``"lbfgs"``: limited-memory BFGS (two-loop recursion, memory 10) with a weak-Wolfe bracketing line
  search (Armijo c1 = 1e-4, curvature c2 = 0.9, expansion x2) that treats a non-finite objective or
  gradient (``+inf`` from an indefinite Laplace point, NaN from a failed factorisation) as a rejected
  trial point and shrinks the bracket;
- ``"adam"``: Adam (beta = 0.9, 0.999); a non-finite objective or gradient undoes the step, resets the
  moments and halves the learning rate.

A :class:`~lmpcc.models.laplace.LaplaceModeError` (``LaplaceOptions(on_failure="raise")``) or any other
``RuntimeError``/``LinAlgError`` raised by the objective counts as a rejected (non-finite) point too, and
so does an evaluation after which ``model.diagnostics.converged`` is False (an unconverged Laplace mode).
Both keep the parameters of the best finite objective seen, stop early when the best value has not
improved by ``tol * max(1, |best|)`` for ``patience`` iterations (or the gradient's largest entry is
below ``gtol``), and may restart from random re-initialisations of the hyperparameters, keeping the best
run. A model may define ``sample_hyperparameters(generator)`` to control the re-initialisation; the
default draws every constrained parameter around its initial value (multiplicative log-normal for
positive-type constraints, uniform inside a two-sided interval, additive normal when unconstrained).

Example::

    from lmpcc.models import LaplaceGP, StudentTLikelihood, fit
    model = LaplaceGP(train_x, train_y, likelihood=StudentTLikelihood(), transform="standardize")
    record = fit(model, optimizer="lbfgs", max_iter=100, progress=False)
    print(record.best_value, record.converged)
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import torch

from lmpcc.models.priors import HyperPriors, log_prior, resolve_prior

__all__ = ["FitRecord", "fit", "randomize_hyperparameters"]


@dataclass
class FitRecord:
    """Outcome of :func:`fit`.

    Attributes:
        history: log marginal likelihood after each iteration of the best run (maximised quantity).
        best_value: the best log marginal likelihood (the model holds the matching parameters).
        iterations: optimiser iterations of the best run.
        evaluations: objective evaluations over all runs.
        time: wall-clock seconds over all runs.
        restarts: number of random restarts performed (0 = only the initial values).
        restart_values: best log marginal likelihood of each run (index 0 = initial values).
        best_restart: index of the run whose parameters were kept.
        converged: whether the kept run met the stopping rule (not just ``max_iter``).
        rejected: non-finite evaluations that were rejected (all runs).
        optimizer: ``"lbfgs"`` or ``"adam"``.
        message: why the kept run stopped.
        histories: ``history`` of every run.
        log_marginal_likelihood: log p(y | theta) at the kept parameters (= ``best_value`` for ML-II).
        log_prior: log p(theta) there (0 for ML-II without registered priors).
        prior: the :class:`~lmpcc.models.priors.HyperPriors` used (``to_dict()``), or None (ML-II).
        threads: torch intra-op threads the fit ran with.
    """

    history: list[float]
    best_value: float
    iterations: int
    evaluations: int
    time: float
    restarts: int
    restart_values: list[float]
    best_restart: int
    converged: bool
    rejected: int
    optimizer: str
    message: str
    histories: list[list[float]] = field(default_factory=list)
    log_marginal_likelihood: float = math.nan
    log_prior: float = 0.0
    prior: dict | None = None
    threads: int = 0


class _Objective:
    """Loss ``-lml`` and its gradient over a flat vector of the trainable parameters."""

    def __init__(self, model: torch.nn.Module, params: list[torch.nn.Parameter], prior=None) -> None:
        self.model = model
        self.params = params
        self.prior = prior
        self.evaluations = 0
        self.rejected = 0

    def get(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self.params]).to(torch.float64).clone()

    def set(self, x: torch.Tensor) -> None:
        i = 0
        with torch.no_grad():
            for p in self.params:
                k = p.numel()
                p.copy_(x[i : i + k].view_as(p).to(p.dtype))
                i += k

    def __call__(self, x: torch.Tensor) -> tuple[float, torch.Tensor | None]:
        self.set(x)
        self.evaluations += 1
        for p in self.params:
            p.grad = None
        try:
            loss = -self.model.log_marginal_likelihood() - log_prior(self.model, self.prior)
        except (RuntimeError, ValueError, torch.linalg.LinAlgError) as err:  # a failed factorisation
            if isinstance(err, ValueError) and "invalid" in str(err) and "allowed" in str(err):
                raise  # a user-facing validation error, not a numerical failure
            self.rejected += 1
            return math.inf, None
        value = float(loss.detach())
        diag = getattr(self.model, "diagnostics", None)
        if not math.isfinite(value) or getattr(diag, "converged", True) is False:
            # an unconverged Laplace mode gives neither the evidence nor its gradient: reject the point
            self.rejected += 1
            return math.inf, None
        if loss.requires_grad:
            loss.backward()
        grad = torch.cat(
            [
                (p.grad if p.grad is not None else torch.zeros_like(p)).detach().reshape(-1).to(torch.float64)
                for p in self.params
            ]
        )
        if not torch.isfinite(grad).all():
            self.rejected += 1
            return math.inf, None
        return value, grad


def _lbfgs(
    obj: _Objective,
    max_iter: int,
    lr: float,
    tol: float,
    gtol: float,
    patience: int,
    bar: Callable[[float], None],
) -> tuple[list[float], torch.Tensor, float, bool, str, int]:
    x = obj.get()
    f, g = obj(x)
    if g is None:
        return [], x, math.inf, False, "objective not finite at the initial hyperparameters", 0
    history = [-f]
    best_f, best_x = f, x.clone()
    S: list[torch.Tensor] = []
    Y: list[torch.Tensor] = []
    stall = 0
    max_step = 5.0  # largest change of any raw parameter in a steepest-descent trial step
    max_expand = 1e4  # largest change of a raw parameter after expansion along a still-falling direction
    it = 0
    msg = "max_iter reached"
    converged = False
    while it < max_iter:
        if float(g.abs().max()) <= gtol:
            converged, msg = True, f"gradient below gtol = {gtol:g}"
            break
        d, slope = _lbfgs_direction(g, S, Y, lr)
        # Steepest-descent steps (no curvature memory yet) change no raw parameter by more than max_step;
        # quasi-Newton steps start at t = 1 unscaled: a parameter running off towards a flat limit (an
        # irrelevant input's lengthscale -> inf) needs long steps, and capping the whole step would
        # throttle every other parameter with it. Non-finite trial points only shrink the bracket.
        dmax = max(float(d.abs().max()), 1e-300)
        t = min(1.0, max_step / dmax) if not S else 1.0
        t_max = max(t, max_expand / dmax)
        best_trial, flat = _wolfe_search(obj, x, f, d, slope, t, t_max)
        if best_trial is None:
            if S:
                S.clear()
                Y.clear()
                obj.set(x)
                continue  # retry along steepest descent
            obj.set(x)
            if flat:
                msg = "objective flat at round-off level along the steepest descent"
                converged = True
            else:
                msg = "line search failed along steepest descent"
                converged = float(g.abs().max()) <= 1e3 * gtol
            break
        x_new, f_new, g_new = best_trial
        it += 1
        _remember_curvature(S, Y, x_new - x, g_new - g)
        improvement = best_f - f_new
        x, f, g = x_new, f_new, g_new
        history.append(-f)
        bar(-f)
        if f < best_f:
            best_f, best_x = f, x.clone()
        if improvement <= tol * max(1.0, abs(best_f)):
            stall += 1
            if stall >= patience:
                converged, msg = True, f"no improvement > tol for {patience} iterations"
                break
        else:
            stall = 0
    return history, best_x, best_f, converged, msg, it


def _lbfgs_direction(
    g: torch.Tensor, S: list[torch.Tensor], Y: list[torch.Tensor], lr: float
) -> tuple[torch.Tensor, float]:
    """Search direction ``d = -H g`` by the two-loop recursion over the memory (S, Y), and its slope g.d.

    When d is no descent direction the memory is forgotten (S and Y cleared in place) and d is the
    steepest descent scaled so that its largest entry is at most ``lr``."""
    q = g.clone()
    alphas = []
    for s, y in zip(reversed(S), reversed(Y)):
        rho = 1.0 / float(y @ s)
        a = rho * float(s @ q)
        alphas.append((rho, a))
        q -= a * y
    if S:
        gamma = float(S[-1] @ Y[-1]) / float(Y[-1] @ Y[-1])
    else:
        gamma = lr / max(1.0, float(g.abs().max()))
    r = gamma * q
    for (s, y), (rho, a) in zip(zip(S, Y), reversed(alphas)):
        b = rho * float(y @ r)
        r += (a - b) * s
    d = -r
    slope = float(g @ d)
    if not slope < 0:
        S.clear()
        Y.clear()
        d = -g * (lr / max(1.0, float(g.abs().max())))
        slope = float(g @ d)
    return d, slope


def _wolfe_search(
    obj: _Objective, x: torch.Tensor, f: float, d: torch.Tensor, slope: float, t: float, t_max: float
) -> tuple[tuple[torch.Tensor, float, torch.Tensor] | None, bool]:
    """Weak Wolfe line search along ``d`` from ``x`` (loss ``f``, slope ``g.d``), first trial step ``t``.

    Returns the best sufficient-decrease point ``(x, f, g)`` found (None: none), and whether the search
    stopped without one because the predicted decrease fell below the round-off level of the objective."""
    noise = 1e-12 * (1.0 + abs(f))  # round-off level of the objective
    flat = False
    # weak Wolfe line search by bracketing (Lewis & Overton): a step that satisfies Armijo but along
    # which the objective still falls steeply is expanded (x2), one that fails Armijo or is
    # non-finite shrinks the bracket; a sufficient-decrease point found on the way is kept.
    lo, hi = 0.0, math.inf
    best_trial = None
    for _ in range(30):
        if t * abs(slope) < noise:
            flat = best_trial is None  # the predicted decrease is below round-off
            break
        x_new = x + t * d
        f_new, g_new = obj(x_new)
        if g_new is None or not f_new <= f + 1e-4 * t * slope:
            hi = t
            if g_new is not None and math.isfinite(f_new) and best_trial is None:
                # quadratic interpolation of the minimiser along d, safeguarded inside the bracket
                denom = 2.0 * (f_new - f - slope * t)
                t_q = -slope * t * t / denom if denom > 0 else 0.5 * t
                t = min(max(t_q, lo + 0.1 * (hi - lo)), lo + 0.5 * (hi - lo))
            else:
                t = 0.5 * (lo + hi)
            continue
        if best_trial is None or f_new < best_trial[1]:
            best_trial = (x_new, f_new, g_new)
        if float(g_new @ d) >= 0.9 * slope or t >= t_max:
            break  # curvature condition met (or the expansion limit reached)
        lo = t
        t = 2.0 * t if math.isinf(hi) else 0.5 * (lo + hi)
    return best_trial, flat


def _remember_curvature(
    S: list[torch.Tensor], Y: list[torch.Tensor], s_vec: torch.Tensor, y_vec: torch.Tensor
) -> None:
    """Append the step and the gradient change to the memory (at most 10 pairs) when their curvature is
    positive."""
    if float(s_vec @ y_vec) > 1e-12 * float(s_vec @ s_vec):
        S.append(s_vec)
        Y.append(y_vec)
        if len(S) > 10:
            S.pop(0)
            Y.pop(0)


def _adam(
    obj: _Objective,
    max_iter: int,
    lr: float,
    tol: float,
    gtol: float,
    patience: int,
    bar: Callable[[float], None],
) -> tuple[list[float], torch.Tensor, float, bool, str, int]:
    # Adam (Kingma & Ba 2015, beta = (0.9, 0.999)) on the flat parameter vector; written out rather than
    # torch.optim.Adam, whose first use imports torch._dynamo (seconds of start-up).
    b1, b2, eps = 0.9, 0.999, 1e-8
    x = obj.get()
    best_f, best_x = math.inf, x.clone()
    history: list[float] = []
    m1 = torch.zeros_like(x)
    m2 = torch.zeros_like(x)
    t = 0
    stall = 0
    it = 0
    msg = "max_iter reached"
    converged = False
    last_good = x.clone()
    while it < max_iter:
        f, g = obj(x)
        if g is None:
            # undo the last step, forget the momentum that led there, and shrink the rate
            x = last_good.clone()
            m1.zero_()
            m2.zero_()
            t = 0
            lr *= 0.5
            if lr < 1e-10:
                msg = "learning rate underflow after repeated non-finite objectives"
                break
            continue
        last_good = x.clone()
        it += 1
        history.append(-f)
        bar(-f)
        improvement = best_f - f
        if f < best_f:
            best_f, best_x = f, x.clone()
        if float(g.abs().max()) <= gtol:
            converged, msg = True, f"gradient below gtol = {gtol:g}"
            break
        if improvement <= tol * max(1.0, abs(best_f)):
            stall += 1
            if stall >= patience:
                converged, msg = True, f"no improvement > tol for {patience} iterations"
                break
        else:
            stall = 0
        t += 1
        m1 = b1 * m1 + (1 - b1) * g
        m2 = b2 * m2 + (1 - b2) * g * g
        x = x - lr * (m1 / (1 - b1**t)) / ((m2 / (1 - b2**t)).sqrt() + eps)
    return history, best_x, best_f, converged, msg, it


def randomize_hyperparameters(model: torch.nn.Module, generator: torch.Generator, spread: float = 1.0) -> None:
    """Draw new hyperparameters around the current ones (in place).

    A model method ``sample_hyperparameters(generator)`` takes precedence. Otherwise each trainable
    parameter with a gpytorch constraint ``c`` and value ``v = c.transform(raw)`` becomes
    ``lower + (v - lower) * exp(spread * N(0, 1))`` for one-sided constraints, uniform in ``(lower,
    upper)`` for finite intervals; an unconstrained parameter gets ``+ spread * N(0, 1)``.
    """
    hook = getattr(model, "sample_hyperparameters", None)
    if callable(hook):
        hook(generator)
        return
    with torch.no_grad():
        for module in model.modules():
            for pname, p in module._parameters.items():
                if p is None or not p.requires_grad:
                    continue
                z = torch.randn(p.shape, generator=generator, dtype=torch.float64).to(p.dtype)
                constraint = getattr(module, pname + "_constraint", None) if pname.startswith("raw_") else None
                if constraint is None:
                    p.add_(spread * z)
                    continue
                lower = float(constraint.lower_bound.max())
                upper = float(constraint.upper_bound.min())
                v = constraint.transform(p)
                if math.isfinite(lower) and math.isfinite(upper):
                    u = torch.rand(p.shape, generator=generator, dtype=torch.float64).to(p.dtype)
                    new = lower + (upper - lower) * (0.02 + 0.96 * u)
                elif math.isfinite(lower):
                    new = lower + (v - lower).clamp_min(1e-6) * torch.exp(spread * z)
                else:
                    new = v + spread * z
                p.copy_(constraint.inverse_transform(new))


def fit(
    model: torch.nn.Module,
    optimizer: str = "lbfgs",
    max_iter: int | None = None,
    lr: float | None = None,
    tol: float = 1e-9,
    patience: int | None = None,
    restarts: int = 0,
    progress: bool = True,
    seed: int | None = None,
    gtol: float = 1e-5,
    prior: str | HyperPriors | None = None,
    threads: int | str = "auto",
) -> FitRecord:
    """Train the hyperparameters of ``model`` by maximising ``model.log_marginal_likelihood()`` (ML-II) or,
    with ``prior``, the log posterior ``log_marginal_likelihood() + log p(theta)`` (MAP-II).

    Args:
        model: a :class:`~lmpcc.models.base.ProbabilisticModel` (any module with a differentiable
            ``log_marginal_likelihood()``); all parameters with ``requires_grad`` are trained.
        optimizer: ``"lbfgs"`` or ``"adam"``.
        max_iter: iterations per run (default 200 for L-BFGS, 1000 for Adam).
        lr: L-BFGS: scale of the first (steepest-descent) step, default 1; Adam: learning rate, default 0.05.
        tol: relative improvement below which an iteration counts as stalled.
        patience: stalled iterations before stopping (default 1 for L-BFGS, 50 for Adam). With the defaults
            L-BFGS stops like scipy's L-BFGS-B (``factr`` 1e7 ~ relative 2.2e-9, ``pgtol`` 1e-5, as GPy uses).
        restarts: additional runs from random re-initialisations (see :func:`randomize_hyperparameters`).
        progress: show a tqdm progress bar.
        seed: seed of the re-initialisation generator.
        gtol: stop when the largest gradient entry (raw parameters) is below this.
        prior: hyperparameter priors (:mod:`lmpcc.models.priors`): a :class:`HyperPriors`, ``"default"``
            or None / ``"none"`` (ML-II, the default of this low-level function; ``lmpcc.learn.train`` and
            ``lmpcc train`` default to MAP-II). Priors registered on the modules the gpytorch way are
            always included. Restarts are ranked by this objective.
        threads: torch intra-op threads during the fit: an integer, or ``"auto"`` (default): one thread
            up to :data:`SINGLE_THREAD_MAX_N` training points, torch's setting above. A Laplace or exact-GP
            evaluation at a few hundred points is a chain of small factorisations whose threads only
            contend (``benchmarks/models.py --threads-n`` times both). The previous setting is restored
            afterwards.

    Returns:
        A :class:`FitRecord`; the model is left with the parameters of the best run, in its previous
        train/eval mode.

    Raises:
        ValueError: unknown optimiser or invalid settings.
        RuntimeError: no run reached a finite objective.
    """
    settings = _settings(optimizer, max_iter, lr, patience, restarts, tol, gtol)
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("fit: the model has no trainable parameters (requires_grad)")
    prior_obj = resolve_prior(prior)
    n_threads = _fit_threads(model, threads)
    was_training = model.training
    model.train()
    generator = torch.Generator().manual_seed(int(seed) if seed is not None else 0)
    initial_state = copy.deepcopy(model.state_dict())
    obj = _Objective(model, params, prior_obj)
    t0 = time.perf_counter()
    with _torch_threads(n_threads):
        best, restart_values, histories = _runs(model, obj, settings, initial_state, generator, progress)
        elapsed = time.perf_counter() - t0
    if best is None:
        model.load_state_dict(initial_state)
        model.train(was_training)
        raise RuntimeError(
            "fit: no run reached a finite log marginal likelihood; check the data and the initial hyperparameters"
        )
    model.load_state_dict(best.state)
    lml, lp = _split_objective(model, prior_obj)
    model.train(was_training)
    return FitRecord(
        history=best.history, best_value=-best.loss, iterations=best.iterations, evaluations=obj.evaluations,
        time=elapsed, restarts=settings.restarts, restart_values=restart_values, best_restart=best.index,
        converged=best.converged, rejected=obj.rejected, optimizer=settings.optimizer, message=best.message,
        histories=histories, log_marginal_likelihood=lml, log_prior=lp,
        prior=None if prior_obj is None else prior_obj.to_dict(), threads=n_threads,
    )


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    """Run the block on ``n`` torch intra-op threads; the previous setting is restored afterwards."""
    previous = torch.get_num_threads()
    if n != previous:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != previous:
            torch.set_num_threads(previous)


@dataclass(frozen=True)
class _Settings:
    """The optimiser settings of :func:`fit`, defaults filled in and checked."""

    optimizer: str
    max_iter: int
    lr: float
    tol: float
    gtol: float
    patience: int
    restarts: int


def _settings(
    optimizer: str, max_iter: int | None, lr: float | None, patience: int | None, restarts: int, tol: float,
    gtol: float,
) -> _Settings:
    """:func:`fit`'s arguments with the optimiser's defaults; a ValueError names an invalid one."""
    opt = str(optimizer).lower()
    if opt not in ("lbfgs", "adam"):
        raise ValueError(f"fit: optimizer = {optimizer!r} is invalid: allowed 'lbfgs' or 'adam'")
    if max_iter is None:
        max_iter = 200 if opt == "lbfgs" else 1000
    if lr is None:
        lr = 1.0 if opt == "lbfgs" else 0.05
    if patience is None:
        patience = 1 if opt == "lbfgs" else 50
    if int(max_iter) < 1:
        raise ValueError(f"fit: max_iter = {max_iter!r} is invalid: allowed integers >= 1")
    if not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"fit: lr = {lr!r} is invalid: allowed (0, inf)")
    if int(patience) < 1:
        raise ValueError(f"fit: patience = {patience!r} is invalid: allowed integers >= 1")
    if int(restarts) < 0:
        raise ValueError(f"fit: restarts = {restarts!r} is invalid: allowed integers >= 0")
    return _Settings(opt, int(max_iter), float(lr), float(tol), float(gtol), int(patience), int(restarts))


@dataclass
class _Run:
    """The best point of one optimiser run: run index, loss (-objective), the model's state there, and the
    run's history, stopping verdict, message and iterations."""

    index: int
    loss: float
    state: dict
    history: list[float]
    converged: bool
    message: str
    iterations: int


def _runs(
    model: torch.nn.Module,
    obj: _Objective,
    settings: _Settings,
    initial_state: dict,
    generator: torch.Generator,
    progress: bool,
) -> tuple[_Run | None, list[float], list[list[float]]]:
    """Run the optimiser from the initial values and from ``settings.restarts`` re-initialisations.

    Returns the best run with a finite loss (None: no run reached one), every run's best objective, and
    every run's history."""
    from tqdm.auto import tqdm

    run = _lbfgs if settings.optimizer == "lbfgs" else _adam
    best = None
    restart_values: list[float] = []
    histories: list[list[float]] = []
    for r in range(settings.restarts + 1):
        if r > 0:
            model.load_state_dict(initial_state)
            randomize_hyperparameters(model, generator)
        desc = f"fit {settings.optimizer} run {r}"
        with tqdm(total=settings.max_iter, disable=not progress, desc=desc, leave=False) as pbar:

            def bar(v: float) -> None:
                pbar.update(1)
                pbar.set_postfix(lml=f"{v:.6g}")

            hist, x_best, f_best, conv, msg, its = run(
                obj, settings.max_iter, settings.lr, settings.tol, settings.gtol, settings.patience, bar
            )
        histories.append(hist)
        restart_values.append(-f_best)
        if math.isfinite(f_best) and (best is None or f_best < best.loss):
            obj.set(x_best)
            best = _Run(r, f_best, copy.deepcopy(model.state_dict()), hist, conv, msg, its)
    return best, restart_values, histories


SINGLE_THREAD_MAX_N = 2000
"""Up to this many training points :func:`fit` runs on one torch thread by default (``threads="auto"``)."""


def _fit_threads(model: torch.nn.Module, threads: int | str) -> int:
    if threads == "auto":
        n = getattr(model, "num_data", None)
        if n is None:
            x = getattr(model, "train_x", None)
            n = int(x.shape[0]) if isinstance(x, torch.Tensor) else SINGLE_THREAD_MAX_N + 1
        return 1 if int(n) <= SINGLE_THREAD_MAX_N else torch.get_num_threads()
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"fit: threads = {threads!r} is invalid: allowed 'auto' or integers >= 1")
    return int(threads)


def _split_objective(model: torch.nn.Module, prior: HyperPriors | None) -> tuple[float, float]:
    """(log marginal likelihood, log prior) at the model's current parameters."""
    with torch.no_grad():
        try:
            lml = float(model.log_marginal_likelihood())
        except (RuntimeError, ValueError, torch.linalg.LinAlgError):
            lml = math.nan
        lp = float(log_prior(model, prior))
    return lml, lp
