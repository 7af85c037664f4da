"""Arc-length parameterised reference path, its CasADi form, projection and contouring/lag errors.

The reference is a planar curve p_ref(theta) = (X_ref(theta), Y_ref(theta)) with theta the arc length [m].
It is built in two passes:

1. a cubic spline (not-a-knot; or shape-preserving PCHIP) through the waypoints in the chord-length
   parameter t;
2. the arc length s(t) of that spline (Gauss-Legendre quadrature per segment), then a second cubic spline
   of X and Y against s sampled every ``resolution`` metres, so that |p_ref'(theta)| = 1 to within the
   sampling error (checked: < 1e-4 for the project's scenarios).

Both ends are extended by straight lines along the end tangents (``extension`` metres), so the
prediction horizon never runs off the spline.

Derived quantities (standard planar-curve identities):
    phi(theta)   = atan2(Y', X')                          heading [rad], unwrapped (continuous)
    kappa(theta) = (X' Y'' - Y' X'') / (X'^2 + Y'^2)^1.5   curvature [1/m], > 0 turning left

Errors of a position (X, Y) against the path point at theta (vehicle-mpcc.md §7):
    e_Con = -sin(phi) (X - X_ref) + cos(phi) (Y - Y_ref)   lateral, positive to the left [m]
    e_Lag =  cos(phi) (X - X_ref) + sin(phi) (Y - Y_ref)   longitudinal, positive ahead of theta [m]

The CasADi form (:meth:`ReferencePath.casadi_functions`) uses B-spline interpolants of X_ref, Y_ref and
phi sampled on the same grid; they are twice differentiable, which the exact-Hessian NLP solvers need.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from scipy.interpolate import CubicSpline, PchipInterpolator

__all__ = ["LOCAL_FIELDS", "Projection", "ReferencePath", "contouring_lag", "local_errors"]

LOCAL_FIELDS = ("theta", "x", "dx", "ddx", "dddx", "y", "dy", "ddy", "dddy", "phi", "kappa", "dkappa")
"""Per-stage parameters of the local path model: expansion point theta_bar [m], X_ref and its first three
theta-derivatives, the same for Y_ref, heading [rad], curvature [1/m] and its derivative [1/m^2]."""


def local_errors(x: Any, y: Any, theta: Any, p: Any) -> tuple[Any, Any]:
    """(e_Con, e_Lag) against the local path model with parameters ``p`` (:data:`LOCAL_FIELDS`).

    With D = theta - theta_bar the path is the cubic Taylor polynomial of the spline,
    X_ref = X + dX D + ddX D^2/2 + dddX D^3/6 (same for Y; exact within one spline segment), and
    phi = phi_bar + kappa D + dkappa D^2/2. Pure polynomial/trigonometric expressions, so the NLP's
    derivatives are cheap; valid while |D| stays a few metres (the NLP bounds it).
    """
    d = theta - p[0]
    d2 = d * d
    d3 = d2 * d
    xr = p[1] + p[2] * d + p[3] * d2 / 2.0 + p[4] * d3 / 6.0
    yr = p[5] + p[6] * d + p[7] * d2 / 2.0 + p[8] * d3 / 6.0
    phi = p[9] + p[10] * d + p[11] * d2 / 2.0
    return contouring_lag(x, y, xr, yr, phi)


# 5-point Gauss-Legendre nodes/weights on [0, 1] for the arc length of each spline segment.
_GL_X, _GL_W = np.polynomial.legendre.leggauss(5)
_GL_X = 0.5 * (_GL_X + 1.0)
_GL_W = 0.5 * _GL_W


@dataclass(frozen=True)
class Projection:
    """Result of projecting a position onto the path.

    Attributes:
        theta: arc length of the closest point [m].
        distance: Euclidean distance to that point [m].
        e_con: signed contouring error at theta [m] (positive left of the path).
        e_lag: lag error at theta [m] (close to 0 at a converged projection).
        iterations: Newton iterations used.
        method: ``"newton"`` (local, from the guess) or ``"global"`` (sampled search then Newton).
    """

    theta: float
    distance: float
    e_con: float
    e_lag: float
    iterations: int
    method: str


def contouring_lag(x: Any, y: Any, x_ref: Any, y_ref: Any, phi: Any) -> tuple[Any, Any]:
    """(e_Con, e_Lag) of position (x, y) against the path point (x_ref, y_ref) with heading phi.

    Works on numpy arrays and on CasADi symbols (one definition for the controller and the tests).
    """
    sym = any(isinstance(v, (ca.SX, ca.MX, ca.DM)) for v in (x, y, x_ref, y_ref, phi))
    sin, cos = (ca.sin, ca.cos) if sym else (np.sin, np.cos)
    dx = x - x_ref
    dy = y - y_ref
    e_con = -sin(phi) * dx + cos(phi) * dy
    e_lag = cos(phi) * dx + sin(phi) * dy
    return e_con, e_lag


def _validate_waypoints(x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
    xa = np.asarray(x, dtype=float).reshape(-1)
    ya = np.asarray(y, dtype=float).reshape(-1)
    if xa.shape != ya.shape:
        raise ValueError(
            f"ReferencePath waypoints are invalid: x has {xa.size} entries and y has {ya.size}; they must match"
        )
    if xa.size < 2:
        raise ValueError(f"ReferencePath waypoints are invalid: got {xa.size} point(s), need at least 2")
    if not (np.all(np.isfinite(xa)) and np.all(np.isfinite(ya))):
        raise ValueError("ReferencePath waypoints are invalid: they contain NaN or inf")
    d = np.hypot(np.diff(xa), np.diff(ya))
    if np.any(d < 1e-6):
        i = int(np.argmin(d))
        raise ValueError(
            f"ReferencePath waypoints are invalid: points {i} and {i + 1} coincide "
            f"({xa[i]:g}, {ya[i]:g}); consecutive waypoints must be distinct"
        )
    return xa, ya


class ReferencePath:
    """Smooth arc-length parameterised path through waypoints.

    Args:
        x, y: waypoint coordinates [m] (at least 2 distinct consecutive points).
        resolution: arc-length spacing of the re-parameterised spline and of the CasADi grid [m].
        extension: length of the straight extensions added before the first and after the last
            waypoint [m]; theta = 0 is the start of the first extension.
        method: first-pass interpolation through the waypoints: ``"cubic"`` (not-a-knot cubic spline,
            C2) or ``"pchip"`` (shape-preserving piecewise cubic in the chord parameter: no overshoot
            between waypoints, e.g. gate centres of a lane change). The second pass is a C2 cubic spline
            in the arc length either way.
    """

    def __init__(
        self, x: Any, y: Any, resolution: float = 0.5, extension: float = 60.0, method: str = "cubic"
    ) -> None:
        if method not in ("cubic", "pchip"):
            raise ValueError(f"ReferencePath.method = {method!r} is invalid: allowed 'cubic', 'pchip'")
        if not (np.isfinite(resolution) and 0.01 <= resolution <= 10.0):
            raise ValueError(
                f"ReferencePath.resolution = {resolution!r} is invalid: allowed range [0.01, 10] m"
            )
        if not (np.isfinite(extension) and 0.0 <= extension <= 1e4):
            raise ValueError(f"ReferencePath.extension = {extension!r} is invalid: allowed range [0, 1e4] m")
        xa, ya = _validate_waypoints(x, y)
        self.waypoints = np.column_stack([xa, ya])
        self.resolution = float(resolution)
        self.extension = float(extension)

        # Pass 1: chord-length spline through the waypoints (a straight line for two points).
        t = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xa), np.diff(ya)))])
        if method == "cubic":
            sx = CubicSpline(t, xa, bc_type="not-a-knot")
            sy = CubicSpline(t, ya, bc_type="not-a-knot")
        else:
            sx = PchipInterpolator(t, xa)
            sy = PchipInterpolator(t, ya)
        # Arc length at each knot by Gauss-Legendre quadrature of |p'(t)| over each segment.
        h = np.diff(t)
        tq = t[:-1, None] + h[:, None] * _GL_X[None, :]
        speed = np.hypot(sx(tq, 1), sy(tq, 1))
        seg_len = (speed * _GL_W[None, :]).sum(axis=1) * h
        s_knots = np.concatenate([[0.0], np.cumsum(seg_len)])
        core_len = float(s_knots[-1])

        # Pass 2: sample t(s) on a uniform s grid (Newton on s(t) = s within each segment), refit in s.
        n_core = max(int(np.ceil(core_len / self.resolution)), 2)
        s_core = np.linspace(0.0, core_len, n_core + 1)
        t_core = np.interp(s_core, s_knots, t)
        for _ in range(8):
            # s(t) by quadrature from the segment start
            seg = np.clip(np.searchsorted(t, t_core, side="right") - 1, 0, len(h) - 1)
            t0 = t[seg]
            tq = t0[:, None] + (t_core - t0)[:, None] * _GL_X[None, :]
            sp = np.hypot(sx(tq, 1), sy(tq, 1))
            s_now = s_knots[seg] + (sp * _GL_W[None, :]).sum(axis=1) * (t_core - t0)
            v = np.hypot(sx(t_core, 1), sy(t_core, 1))
            t_core = np.clip(t_core - (s_now - s_core) / v, t[0], t[-1])
        px = sx(t_core)
        py = sy(t_core)

        # Straight extensions along the end tangents.
        d0 = np.array([sx(t[0], 1), sy(t[0], 1)])
        d0 /= np.linalg.norm(d0)
        d1 = np.array([sx(t[-1], 1), sy(t[-1], 1)])
        d1 /= np.linalg.norm(d1)
        n_ext = int(np.ceil(self.extension / self.resolution)) if self.extension > 0 else 0
        ext = self.resolution * np.arange(1, n_ext + 1)
        pre_x = xa[0] - d0[0] * ext[::-1]
        pre_y = ya[0] - d0[1] * ext[::-1]
        post_x = xa[-1] + d1[0] * ext
        post_y = ya[-1] + d1[1] * ext
        ext_len = n_ext * self.resolution
        s_grid = np.concatenate([-ext[::-1], s_core, core_len + ext]) + ext_len
        gx = np.concatenate([pre_x, px, post_x])
        gy = np.concatenate([pre_y, py, post_y])

        self._sx = CubicSpline(s_grid, gx, bc_type="natural")
        self._sy = CubicSpline(s_grid, gy, bc_type="natural")
        self.theta_grid = s_grid
        self.length = float(s_grid[-1])
        self.theta_start = float(ext_len)
        """theta of the first waypoint [m]."""
        self.theta_end = float(ext_len + core_len)
        """theta of the last waypoint [m]."""
        self._phi_grid = np.unwrap(np.arctan2(self._sy(s_grid, 1), self._sx(s_grid, 1)))
        self._ca: dict[str, ca.Function] | None = None

    # --- numpy evaluation -------------------------------------------------------------------------
    def _clip(self, theta: Any) -> np.ndarray:
        return np.clip(np.asarray(theta, dtype=float), 0.0, self.length)

    def position(self, theta: Any) -> tuple[np.ndarray, np.ndarray]:
        """(X_ref, Y_ref) at arc length theta [m] (clipped to [0, length])."""
        th = self._clip(theta)
        return self._sx(th), self._sy(th)

    def tangent(self, theta: Any) -> tuple[np.ndarray, np.ndarray]:
        """(dX/dtheta, dY/dtheta); a unit vector up to the re-parameterisation error."""
        th = self._clip(theta)
        return self._sx(th, 1), self._sy(th, 1)

    def heading(self, theta: Any) -> np.ndarray:
        """phi(theta) = atan2(Y', X') [rad], on the continuous (unwrapped) branch along the path."""
        dx, dy = self.tangent(theta)
        phi = np.arctan2(dy, dx)
        if hasattr(self, "_phi_grid"):
            # Pick the 2 pi branch of the continuous heading of the grid, as the CasADi phi does.
            cont = np.interp(self._clip(theta), self.theta_grid, self._phi_grid)
            phi = phi + 2.0 * np.pi * np.round((cont - phi) / (2.0 * np.pi))
        return phi

    def curvature(self, theta: Any) -> np.ndarray:
        """kappa(theta) = (X'Y'' - Y'X'')/|p'|^3 [1/m]."""
        th = self._clip(theta)
        dx, dy = self._sx(th, 1), self._sy(th, 1)
        ddx, ddy = self._sx(th, 2), self._sy(th, 2)
        return (dx * ddy - dy * ddx) / np.power(dx * dx + dy * dy, 1.5)

    def errors(self, x: Any, y: Any, theta: Any) -> tuple[np.ndarray, np.ndarray]:
        """(e_Con, e_Lag) [m] of positions (x, y) against the path at theta (numpy)."""
        xr, yr = self.position(theta)
        return contouring_lag(np.asarray(x, float), np.asarray(y, float), xr, yr, self.heading(theta))

    # --- CasADi evaluation ------------------------------------------------------------------------
    def casadi_functions(self) -> dict[str, ca.Function]:
        """CasADi functions ``x_ref``, ``y_ref``, ``phi`` of theta (built once, cached).

        x_ref and y_ref are cubic B-spline interpolants of the numpy spline on ``theta_grid`` (they agree
        with it to about 1 mm between grid points); phi = atan2(y_ref', x_ref') is derived from them, so
        heading and position stay consistent and every derivative the NLP needs exists. Outside
        [0, length] the B-splines extrapolate; the NLP keeps theta in range by bounds.
        """
        if self._ca is None:
            g = [self.theta_grid]
            fx = ca.interpolant("path_x", "bspline", g, self._sx(self.theta_grid))
            fy = ca.interpolant("path_y", "bspline", g, self._sy(self.theta_grid))
            # an SX function holding call nodes to the B-splines' derivatives (an MX one would be inlined
            # into SX callers, which B-splines do not support)
            th = ca.SX.sym("theta")
            phi = ca.atan2(ca.jacobian(fy(th), th), ca.jacobian(fx(th), th))
            self._ca = {"x_ref": fx, "y_ref": fy, "phi": ca.Function("path_phi", [th], [phi])}
        return self._ca

    def casadi_errors(self, x: Any, y: Any, theta: Any) -> tuple[Any, Any]:
        """Symbolic (e_Con, e_Lag) for CasADi expressions x, y, theta."""
        f = self.casadi_functions()
        return contouring_lag(x, y, f["x_ref"](theta), f["y_ref"](theta), f["phi"](theta))

    def local_parameters(self, theta_bar: Any) -> np.ndarray:
        """(n, 12) local path-model parameters (:data:`LOCAL_FIELDS`) at expansion points theta_bar [m]."""
        th = np.atleast_1d(self._clip(theta_bar))
        n, h = th.size, 1e-3
        # every derivative of both splines at th - h, th, th + h in one piecewise-cubic evaluation each
        # (runs every control step: 12 separate spline calls took 0.4 ms)
        pts = np.concatenate([np.clip(th - h, 0.0, self.length), th, np.clip(th + h, 0.0, self.length)])
        X, Y = _cubic_derivatives(self._sx, pts), _cubic_derivatives(self._sy, pts)

        def kappa(sl: slice) -> np.ndarray:
            dx, dy, ddx, ddy = X[1, sl], Y[1, sl], X[2, sl], Y[2, sl]
            return (dx * ddy - dy * ddx) / np.power(dx * dx + dy * dy, 1.5)

        lo, mid, hi = slice(0, n), slice(n, 2 * n), slice(2 * n, 3 * n)
        # the central difference of kappa over the clipped points, as curvature(th +- h) gives it
        dk = (kappa(hi) - kappa(lo)) / (2.0 * h)
        phi = np.arctan2(Y[1, mid], X[1, mid])
        cont = np.interp(th, self.theta_grid, self._phi_grid)
        phi = phi + 2.0 * np.pi * np.round((cont - phi) / (2.0 * np.pi))
        return np.column_stack([th, *X[:, mid], *Y[:, mid], phi, kappa(mid), dk])

    # --- projection -------------------------------------------------------------------------------
    def project(
        self,
        x: float,
        y: float,
        theta_guess: float | None = None,
        *,
        max_iter: int = 20,
        trust_region: float = 2.0,
        tol: float = 1e-8,
    ) -> Projection:
        """Closest path point to (x, y) by Newton on f(theta) = |p_ref(theta) - p|^2 / 2.

        f'  = (p_ref - p) . p_ref',   f'' = |p_ref'|^2 + (p_ref - p) . p_ref''.
        From ``theta_guess`` the iterate is kept within +-``trust_region`` of the guess; if there is no
        guess, Newton does not converge in ``max_iter`` iterations, or it ends on the trust-region
        boundary, a global sampled search over the whole path (every ``resolution`` metres) picks the
        start instead and Newton refines it.
        """
        if not (np.isfinite(x) and np.isfinite(y)):
            raise ValueError(f"ReferencePath.project: position ({x!r}, {y!r}) is invalid: must be finite")
        if theta_guess is not None:
            if not np.isfinite(theta_guess):
                raise ValueError(
                    f"ReferencePath.project: theta_guess = {theta_guess!r} is invalid: must be finite"
                )
            th, it, ok = self._newton(x, y, float(theta_guess), max_iter, trust_region, tol)
            if ok:
                return self._result(x, y, th, it, "newton")
        # Global: nearest grid sample, then Newton inside one grid cell either side.
        gx, gy = self._sx(self.theta_grid), self._sy(self.theta_grid)
        i = int(np.argmin((gx - x) ** 2 + (gy - y) ** 2))
        th, it, _ = self._newton(x, y, float(self.theta_grid[i]), max_iter, 1.01 * self.resolution, tol)
        return self._result(x, y, th, it, "global")

    def _newton(
        self, x: float, y: float, th0: float, max_iter: int, trust: float, tol: float
    ) -> tuple[float, int, bool]:
        lo = max(0.0, th0 - trust)
        hi = min(self.length, th0 + trust)
        th = min(max(th0, lo), hi)
        for k in range(1, max_iter + 1):
            ex, ey = self._sx(th) - x, self._sy(th) - y
            d1x, d1y = self._sx(th, 1), self._sy(th, 1)
            d2x, d2y = self._sx(th, 2), self._sy(th, 2)
            g = ex * d1x + ey * d1y
            hss = d1x * d1x + d1y * d1y + ex * d2x + ey * d2y
            # A non-convex point (far on the inside of a tight bend) gets a unit-metric gradient step.
            step = -g / hss if hss > 1e-9 else -g
            new = min(max(th + step, lo), hi)
            if abs(new - th) < tol:
                th = new
                boundary = (th <= lo + 1e-9 and lo > 0.0) or (th >= hi - 1e-9 and hi < self.length)
                return float(th), k, not boundary
            th = new
        return float(th), max_iter, False

    def _result(self, x: float, y: float, th: float, it: int, method: str) -> Projection:
        xr, yr = self._sx(th), self._sy(th)
        e_con, e_lag = contouring_lag(x, y, xr, yr, float(np.arctan2(self._sy(th, 1), self._sx(th, 1))))
        return Projection(
            theta=float(th),
            distance=float(np.hypot(x - xr, y - yr)),
            e_con=float(e_con),
            e_lag=float(e_lag),
            iterations=it,
            method=method,
        )


def _cubic_derivatives(spl: Any, t: np.ndarray) -> np.ndarray:
    """(4, n): value and first three derivatives of a scipy ``CubicSpline`` at t (inside its breakpoints),
    from its piecewise coefficients c[m, i] of (t - x_i)^(3 - m)."""
    x, c = spl.x, spl.c
    i = np.clip(np.searchsorted(x, t, side="right") - 1, 0, x.size - 2)
    d = t - x[i]
    c0, c1, c2, c3 = c[0, i], c[1, i], c[2, i], c[3, i]
    return np.stack([((c0 * d + c1) * d + c2) * d + c3, (3.0 * c0 * d + 2.0 * c1) * d + c2, 6.0 * c0 * d + 2.0 * c1,
                     6.0 * c0])
