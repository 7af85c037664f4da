"""Covariance of (v_y, r) along the horizon, carried as stage-wise states (vehicle-mpcc.md §8).

With s = [v_y, r] and the learned force mismatch d ~ N(mu_d, Sigma_d) over stage k, the linearised
propagation (EKF-like, cross-covariances with d and with the other states dropped) is

    Sigma_{k+1} = A_k Sigma_k A_k^T + B_k Sigma_d,k B_k^T,      Sigma_0 = 0,

    A_k = d Phi_s / d s (x_k, u_k),   B_k = d Phi_s / d d (x_k, u_k),   Sigma_d,k = diag(var(z_k)),

with Phi the stage map of the corrected model (learned mean included). Sigma is symmetric, so a stage
carries its 3 unique entries ``[S_vv, S_vr, S_rr]`` [(m/s)^2, m/s rad/s, (rad/s)^2] as extra states with
their own gap constraint ``Sigma_{k+1} - f_Sigma(x_k, u_k, Sigma_k) = 0``: the NLP keeps its block-banded
stage structure (HPIPM, FATROP).

:func:`propagate` is written with plain arithmetic on the entries, so the same function runs on numpy
arrays and on CasADi expressions.
"""

from __future__ import annotations

from typing import Any

__all__ = ["N_SIGMA", "SIGMA_NAMES", "propagate", "sigma_matrix"]

SIGMA_NAMES = ("sigma_vy_vy", "sigma_vy_r", "sigma_r_r")
"""The unique entries of Sigma over s = [v_y, r], in the order of the stage-wise states."""
N_SIGMA = len(SIGMA_NAMES)


def sigma_matrix(s3: Any) -> list[list[Any]]:
    """[[S_vv, S_vr], [S_vr, S_rr]] from the 3 unique entries (nested lists of the entries' type)."""
    return [[s3[0], s3[1]], [s3[1], s3[2]]]


def propagate(A: Any, B: Any, s3: Any, var: Any) -> list[Any]:
    """One step ``A Sigma A^T + B diag(var) B^T`` of the 3 unique entries ``s3``.

    Args:
        A: 2x2 (indexable as ``A[i, j]``): d[v_y, r]_{k+1} / d[v_y, r]_k.
        B: 2 x q: d[v_y, r]_{k+1} / d d for the q mismatch channels with a variance.
        s3: ``[S_vv, S_vr, S_rr]`` at stage k.
        var: q variances of the channels [unit of d squared].

    Returns:
        ``[S_vv, S_vr, S_rr]`` at stage k+1 (a list of 3 entries of the inputs' type).
    """
    S = sigma_matrix(s3)
    q = len(var) if not hasattr(var, "shape") else int(var.shape[0])
    AS = [[A[i, 0] * S[0][j] + A[i, 1] * S[1][j] for j in range(2)] for i in range(2)]

    def entry(i: int, j: int) -> Any:
        prop = AS[i][0] * A[j, 0] + AS[i][1] * A[j, 1]
        noise = 0
        for c in range(q):
            noise = noise + B[i, c] * var[c] * B[j, c]
        return prop + noise

    return [entry(0, 0), entry(0, 1), entry(1, 1)]
