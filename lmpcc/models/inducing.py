"""Choice of inducing inputs for sparse models: k-means centres or greedy (pivoted-Cholesky) selection.

Both return an (M, d) float64 tensor in the coordinates of the inputs given (sparse models pass their
standardised inputs).

- :func:`kmeans_inducing`: Lloyd iterations from a k-means++ start. Centres are means of clusters, so they
  lie inside the data cloud but are not data points; good for SVGP/VFE where Z is optimised further.
- :func:`greedy_inducing`: greedy maximisation of the conditional prior variance
  ``k(x, x) - k_Z(x)^T K_ZZ^{-1} k_Z(x)``, i.e. a pivoted Cholesky factorisation of K(X, X) with the largest
  remaining diagonal as pivot. It picks M training points that make the Nystrom error trace
  ``tr(K - Q)`` small for the given kernel (the term that the VFE bound pays for). O(n M^2).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["INDUCING_METHODS", "greedy_inducing", "kmeans_inducing", "select_inducing"]

INDUCING_METHODS = ("kmeans", "greedy", "random")


def _check_inputs(x: torch.Tensor, num_inducing: int) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(x, dtype=torch.float64)
    if x.ndim != 2:
        raise ValueError(f"inducing selection: inputs must be (n, d); got shape {tuple(x.shape)}")
    if not torch.isfinite(x).all():
        raise ValueError("inducing selection: inputs contain NaN or inf")
    n = x.shape[0]
    if not isinstance(num_inducing, int) or isinstance(num_inducing, bool) or not 1 <= num_inducing <= n:
        raise ValueError(f"num_inducing = {num_inducing!r} is invalid: allowed an integer in [1, n = {n}]")
    return x.to(torch.float64)


def kmeans_inducing(x: torch.Tensor, num_inducing: int, *, iters: int = 50, seed: int = 0,
                    max_points: int = 20000) -> torch.Tensor:
    """k-means centres of ``x`` (k-means++ seeding, ``iters`` Lloyd steps, deterministic for a ``seed``).

    Above ``max_points`` rows a random subset is clustered (the centres barely move, the cost drops).
    An empty cluster is re-seeded at the point farthest from its centre.
    """
    x = _check_inputs(x, num_inducing)
    gen = torch.Generator().manual_seed(int(seed))
    if x.shape[0] > max_points:
        x = x[torch.randperm(x.shape[0], generator=gen)[:max_points]]
    n = x.shape[0]
    # k-means++: each new centre drawn with probability proportional to the squared distance.
    centres = [x[torch.randint(n, (1,), generator=gen)].squeeze(0)]
    d2 = ((x - centres[0]) ** 2).sum(-1)
    for _ in range(1, num_inducing):
        total = d2.sum()
        if total <= 0:  # fewer distinct points than centres: take any not yet chosen
            idx = int(torch.randint(n, (1,), generator=gen))
        else:
            idx = int(torch.multinomial(d2 / total, 1, generator=gen))
        centres.append(x[idx])
        d2 = torch.minimum(d2, ((x - x[idx]) ** 2).sum(-1))
    C = torch.stack(centres)
    for _ in range(iters):
        dist = torch.cdist(x, C)
        lab = dist.argmin(1)
        counts = torch.bincount(lab, minlength=num_inducing).to(x.dtype)
        sums = torch.zeros_like(C).index_add_(0, lab, x)
        newC = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1)[:, None], C)
        empty = (counts == 0).nonzero().flatten()
        if empty.numel():
            far = dist.gather(1, lab[:, None]).squeeze(1).argsort(descending=True)
            newC[empty] = x[far[: empty.numel()]]
        if torch.allclose(newC, C, rtol=0, atol=1e-12):
            C = newC
            break
        C = newC
    return C.clone()


def greedy_inducing(x: torch.Tensor, num_inducing: int,
                    kernel: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
                    *, tol: float = 1e-10) -> torch.Tensor:
    """Greedy conditional-variance selection (pivoted Cholesky of K(X, X)).

    Args:
        x: (n, d) candidate inputs.
        num_inducing: M.
        kernel: a gpytorch kernel (or any callable returning a dense or lazy (n, m) covariance); default
            a unit RBF with unit lengthscales.
        tol: stop early when the largest remaining conditional variance falls below ``tol`` times the
            largest prior variance (the rest of the points are then already explained); fewer than M
            points are returned in that case.
    """
    x = _check_inputs(x, num_inducing)
    n = x.shape[0]

    def kcol(i: torch.Tensor) -> torch.Tensor:
        if kernel is None:
            return torch.exp(-0.5 * torch.cdist(x, x[i]) ** 2)
        k = kernel(x, x[i])
        return (k.to_dense() if hasattr(k, "to_dense") else k).to(torch.float64)

    with torch.no_grad():
        if kernel is None:
            diag = torch.ones(n, dtype=torch.float64)
        else:
            dg = kernel(x, x, diag=True)
            diag = (dg.to_dense() if hasattr(dg, "to_dense") else dg).to(torch.float64).clone()
        scale = float(diag.max())
        L = torch.zeros(n, num_inducing, dtype=torch.float64)
        chosen: list[int] = []
        for m in range(num_inducing):
            if chosen:
                diag[torch.tensor(chosen)] = -torch.inf
            j = int(diag.argmax())
            if diag[j] <= tol * scale:
                break
            col = kcol(torch.tensor([j])).squeeze(1) - L[:, :m] @ L[j, :m]
            L[:, m] = col / diag[j].sqrt()
            diag = diag - L[:, m] ** 2
            chosen.append(j)
    return x[torch.tensor(chosen)].clone()


def select_inducing(x: torch.Tensor, num_inducing: int, method: str = "kmeans", *, kernel=None,
                    seed: int = 0) -> torch.Tensor:
    """Dispatch on ``method`` in :data:`INDUCING_METHODS` (``random`` = a seeded subset of the rows)."""
    if method == "kmeans":
        return kmeans_inducing(x, num_inducing, seed=seed)
    if method == "greedy":
        return greedy_inducing(x, num_inducing, kernel)
    if method == "random":
        x = _check_inputs(x, num_inducing)
        gen = torch.Generator().manual_seed(int(seed))
        return x[torch.randperm(x.shape[0], generator=gen)[:num_inducing]].clone()
    raise ValueError(f"inducing method = {method!r} is invalid: allowed {', '.join(INDUCING_METHODS)}")
