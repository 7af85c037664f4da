"""State estimation: what the controller and the data pipeline take as the vehicle's state.

The plant emits sensor signals (:mod:`lmpcc.sim.sensors`); an estimator turns them into the state.
:mod:`lmpcc.estimation.kinematic` holds the one filter (causal in the loop, smoothed offline for
training logs); :class:`StateEstimator` is what the closed loop calls each controller step, with three
modes (:data:`ESTIMATORS`):

- ``"kf"`` (default): the causal kinematic Kalman filter on wheel-speed v_x, INS v_y, gyro r and the
  accelerometers (a test vehicle's state);
- ``"ideal"``: the plant's true v_x, v_y, r (the paper's idealisation: v_y known);
- ``"raw"``: the sensor channels as they come (INS v_y, gyro r with its outliers).

The pose (X, Y, psi) is the INS's in every mode; the other channels pass through unchanged.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from lmpcc.estimation.kinematic import (
    EstimatorParams,
    KinematicFilter,
    filter_signals,
    isolated_outliers,
    smooth,
)

__all__ = [
    "ESTIMATORS",
    "EstimatorParams",
    "KinematicFilter",
    "StateEstimator",
    "filter_signals",
    "isolated_outliers",
    "smooth",
]

ESTIMATORS: tuple[str, ...] = ("kf", "ideal", "raw")
"""State-estimate modes of :class:`StateEstimator`."""


class StateEstimator:
    """Replaces a measurement's v_x, v_y, r by the estimate of the chosen ``mode`` (module docstring).

    ``estimate(measurement, truth)`` returns a copy of the measurement with the estimated v_x, v_y, r;
    ``truth`` (the plant's :class:`~lmpcc.sim.PlantTruth`) is used only by ``"ideal"``.
    """

    def __init__(self, mode: str = "kf", params: EstimatorParams | None = None):
        if mode not in ESTIMATORS:
            raise ValueError(f"StateEstimator: mode = {mode!r} is invalid: allowed {', '.join(ESTIMATORS)}")
        self.mode = mode
        self.params = EstimatorParams() if params is None else params
        if not isinstance(self.params, EstimatorParams):
            raise ValueError(f"StateEstimator: params = {params!r} is invalid: expected EstimatorParams")
        self._filter = KinematicFilter(self.params)

    def __repr__(self) -> str:
        return f"StateEstimator(mode={self.mode!r})"

    def to_dict(self) -> dict[str, Any]:
        """Mode and noise model (for the log metadata and summaries)."""
        return {"mode": self.mode, "params": dataclasses.asdict(self.params)}

    def reset(self) -> None:
        self._filter.reset()

    @property
    def rejected(self) -> int:
        """Measurements the filter's gate rejected since :meth:`reset` (``"kf"`` only)."""
        return self._filter.rejected

    def estimate(self, measurement: Any, truth: Any = None) -> Any:
        if self.mode == "raw":
            return measurement
        if self.mode == "ideal":
            if truth is None:
                raise ValueError("StateEstimator('ideal').estimate: truth is required")
            vx, vy, r = float(truth.vx), float(truth.vy), float(truth.r)
        else:
            m = measurement
            vx, vy, r = self._filter.update(m.t, m.vx, m.vy, m.r, m.ax, m.ay)
        return dataclasses.replace(measurement, vx=vx, vy=vy, r=r)
