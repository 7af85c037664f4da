"""The trained mismatch model as a user holds it: one model per channel, what it was trained on, its folder.

:class:`MismatchModel` predicts all channels at features z, gives each channel's frozen posterior for the
CasADi export and builds the CasADi function ``(x, u) -> (mean, var)`` of the three mismatches
[dF_yF, dF_yR, dr]; :meth:`MismatchModel.save` / :meth:`MismatchModel.load` write and read the model folder
(:mod:`lmpcc.learn.model_folder`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lmpcc.data.dataset import MismatchDataset
from lmpcc.data.features import FeatureSpec, features
from lmpcc.data.targets import TARGET_NAMES, TargetOptions
from lmpcc.learn.spec import TrainSpec
from lmpcc.vehicle.params import VehicleParams

if TYPE_CHECKING:
    import torch

__all__ = ["MismatchModel"]


@dataclass
class MismatchModel:
    """One trained model per mismatch channel and everything needed to evaluate it on new data.

    Attributes:
        models: ``{channel: model}`` (any :class:`lmpcc.models.ProbabilisticModel`), in eval mode.
        spec: the :class:`TrainSpec` used.
        params: nominal vehicle parameters of the targets and features.
        feature_spec: the features z the models take.
        target_options: how the targets were computed.
        train_set: the training data set; ``rows[channel]`` are each model's training rows in it.
    """

    models: dict[str, torch.nn.Module]
    spec: TrainSpec
    params: VehicleParams
    feature_spec: FeatureSpec
    target_options: TargetOptions
    train_set: MismatchDataset
    rows: dict[str, np.ndarray]
    records: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self.models)

    def process_variance(self, channel: str) -> float | None:
        """sigma^2_p of ``channel``'s calibrated variance (:mod:`lmpcc.learn.calibration`), ``None`` for a
        model folder written before the calibration existed."""
        cal = self.records.get(channel, {}).get("calibration")
        return None if cal is None else float(cal["process_variance"])

    def predict(self, z: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
        """``{channel: {"mean", "variance", "observed_variance", "calibrated_variance"}}`` (physical units) at
        features z (q, d). ``variance`` is the latent sigma^2_f*, ``observed_variance`` adds the likelihood's
        noise and ``calibrated_variance`` the plant's share of it, sigma^2_p (:mod:`lmpcc.learn.calibration`;
        missing for a model without calibration)."""
        z = np.asarray(z, dtype=float)
        if z.ndim != 2 or z.shape[1] != self.feature_spec.dim:
            raise ValueError(
                f"MismatchModel.predict: z has shape {z.shape}, expected (q, {self.feature_spec.dim}) "
                f"[{', '.join(self.feature_spec.names)}]"
            )
        import torch

        out = {}
        for name, model in self.models.items():
            model.eval()
            p = model.predict(torch.as_tensor(z, dtype=torch.float64))
            out[name] = {
                "mean": p.mean.detach().numpy().astype(float),
                "variance": p.variance.detach().numpy().astype(float),
                "observed_variance": p.observed_variance.detach().numpy().astype(float),
            }
            pv = self.process_variance(name)
            if pv is not None:
                out[name]["calibrated_variance"] = out[name]["variance"] + pv
        return out

    def posteriors(self) -> dict[str, Any]:
        """``{channel: Posterior}``: the frozen terms of each model for the CasADi export."""
        for m in self.models.values():
            m.eval()
        return {name: m.posterior() for name, m in self.models.items()}

    def casadi_function(self, kind: str = "SX", observed: bool = True) -> Any:
        """``casadi.Function`` ``(x[6], u[3]) -> (mean[3], var[3])`` of ``[dF_yF, dF_yR, dr]``.

        The features z(x, u) (:func:`lmpcc.data.features.features`) composed with the stacked closed-form
        posterior means and variances; channels without a model contribute 0 mean and 0 variance. For any
        CasADi-based MPC; lmpcc's own takes the model through :func:`lmpcc.control.learned_hook`.
        """
        import casadi as ca

        from lmpcc.export import stack_closed_form

        sym = ca.SX.sym if kind == "SX" else ca.MX.sym
        x, u = sym("x", 6), sym("u", 3)
        z = features(x, u, self.params, self.feature_spec)
        posts = self.posteriors()
        stacked = stack_closed_form(posts, kind=kind, observed=observed)
        mean_p, var_p = stacked(z)
        means, vars_ = [], []
        for name in TARGET_NAMES:
            if name in posts:
                i = list(posts).index(name)
                means.append(mean_p[i])
                vars_.append(var_p[i])
            else:
                means.append(0)
                vars_.append(0)
        return ca.Function("learned_mismatch", [x, u], [ca.vertcat(*means), ca.vertcat(*vars_)], ["x", "u"],
                           ["mean", "var"])

    # ---- files --------------------------------------------------------------------------------
    def save(self, out: str | Path) -> Path:
        """Write the model folder (:mod:`lmpcc.learn.model_folder`) as a whole: it is built beside ``out`` and
        replaces it (:func:`lmpcc.io.atomic_dir`), so no file of an earlier model (another channel's posterior,
        an old evaluation) is left in it. ``out`` must be new, empty or a model folder: anything else is
        refused (:class:`lmpcc.output_folder.ForeignFilesError`) and kept."""
        from lmpcc.output_folder import OutputFolder

        with OutputFolder(out, "train", option="MismatchModel.save: out") as folder, folder.replace() as tmp:
            self._write(tmp)
        return Path(out)

    def _write(self, out: Path) -> None:
        """The folder's files in ``out`` (:func:`lmpcc.learn.model_folder.write_model_folder`)."""
        from lmpcc.learn.model_folder import write_model_folder

        write_model_folder(self, out)

    @classmethod
    def load(cls, path: str | Path) -> MismatchModel:
        """Read a model folder written by :meth:`save` (:func:`lmpcc.learn.model_folder.read_model_folder`:
        a bad or edited file raises :class:`lmpcc.models.persistence.ModelFileError` naming the key)."""
        from lmpcc.learn.model_folder import read_model_folder

        return cls(**read_model_folder(path))
