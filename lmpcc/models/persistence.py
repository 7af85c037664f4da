"""Saving and loading trained models: ``save(model, path)`` / ``load(path)``.

A model file is a ``torch.save`` of plain data only (dicts, lists, strings, numbers, tensors), read back
with ``torch.load(weights_only=True)``, so loading a file never runs code from it. It holds

- ``format`` ``"lmpcc-model"``, ``format_version``, ``kind`` (``"single"`` or ``"multi"``);
- per model: ``class`` (e.g. ``"LaplaceGP"``), the constructor settings that are not parameters
  (``init``), descriptions of the kernel, mean, likelihood and transform (``kernel``, ``mean``,
  ``likelihood``, ``transform``), every gpytorch constraint (type and bounds), which parameters are
  trainable, the training data (``train_x``, ``train_y``), the complete ``state_dict`` and the
  ``input_dim`` / ``num_data``;
- ``meta``: lmpcc, torch and gpytorch versions and the save time (informative);
- ``context`` (optional, :func:`save`'s ``context``): plain JSON data the caller binds to the model, e.g.
  ``lmpcc train``'s ``model.json`` content, so that an edited ``model.json`` beside it is detected
  (:func:`load_with_context`);
- ``digest``: SHA-256 over everything above, so a flipped byte is detected even where the zip container
  does not notice.

:func:`load` rebuilds the model from the descriptions, loads the state strictly and checks the digest;
the file is written atomically (:func:`lmpcc.io.atomic_path`; the bytes are built in memory first, so a
full disk is the ``OSError`` it is and not torch's zip-writer message). Only a regular file is read (a
FIFO or a link to a device is named as what it is instead of blocking or reading for ever). Errors are typed:
:class:`CorruptModelFileError` (unreadable, truncated, bad digest, missing keys, inconsistent shapes) and
:class:`ModelMismatchError` (an unknown class or a class other than ``expected``); both derive from
:class:`ModelFileError` (a ``ValueError``).

Supported: :class:`~lmpcc.models.LaplaceGP`, :class:`~lmpcc.models.ExactGP`,
:class:`~lmpcc.models.StudentTProcess`, :class:`~lmpcc.models.SparseGP`, :class:`~lmpcc.models.SVGP`,
:class:`~lmpcc.models.SparseStudentT` and :class:`~lmpcc.models.IndependentMultiOutput` of them, with
any kernel tree of the export registry (:mod:`lmpcc.models.kernel_forms`: Scale/Additive/Product over
Matern, RBF, RQ, Linear, Periodic, Polynomial, Constant, with active_dims), ``ZeroMean`` / ``ConstantMean`` /
``LinearMean`` and every registered likelihood: the lmpcc Gaussian, Student-t, logistic and contaminated
Gaussian ones and any user class derived from :class:`~lmpcc.models.FactorizedLikelihood` (or registered with
:func:`~lmpcc.models.register_likelihood`). A likelihood is saved by its registered name
(``module.QualifiedName``) and its ``constructor_settings()`` (plain data, e.g. ``learn_weight``); loading
looks the name up in the registry of the running process, so the class must be imported there, and a
name that is not registered raises :class:`ModelMismatchError` saying how to register it -- the file
never supplies code. Constraint bounds are restored; custom constraint transform
functions are not (the gpytorch defaults are used).
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import io
import math
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import gpytorch
import torch

from lmpcc.io import atomic_path, file_kind

__all__ = ["FORMAT_VERSION", "CorruptModelFileError", "ModelFileError", "ModelMismatchError", "load",
           "load_with_context", "save"]

FORMAT = "lmpcc-model"
FORMAT_VERSION = 1


class ModelFileError(ValueError):
    """A model file cannot be used."""


class CorruptModelFileError(ModelFileError):
    """The file is unreadable, truncated, fails its digest, or its content is inconsistent."""


class ModelMismatchError(ModelFileError):
    """The file holds a different (or unknown) model class than the one asked for."""


# ---- descriptions of the gpytorch building blocks ----------------------------------------------
def _dims(k) -> list[int] | None:
    ad = getattr(k, "active_dims", None)
    return None if ad is None else [int(i) for i in ad.reshape(-1).tolist()]


def _describe_kernel(k: gpytorch.kernels.Kernel) -> dict:
    """Constructor description of a kernel tree of the export registry (:mod:`lmpcc.models.kernel_forms`)."""
    from lmpcc.models.kernel_forms import KERNEL_FORMS, supported_kernels

    name = type(k).__name__
    form = KERNEL_FORMS.get(name)
    if form is None or type(k) is not getattr(gpytorch.kernels, name, None):
        raise ValueError(f"save: kernel {name} is not supported: allowed {', '.join(supported_kernels())}")
    if len(getattr(k, "batch_shape", torch.Size())):
        raise ValueError(f"save: kernel {name} with a batch shape cannot be saved")
    desc: dict[str, Any] = {"type": name, "active_dims": _dims(k)}
    if form.arity == "leaf" and form.per_dim:
        desc["ard_num_dims"] = k.ard_num_dims
    for setting in form.settings:
        desc[setting] = float(getattr(k, setting)) if setting == "nu" else int(getattr(k, setting))
    if form.arity == "one":
        desc["children"] = [_describe_kernel(k.base_kernel)]
    elif form.arity == "many":
        desc["children"] = [_describe_kernel(c) for c in k.kernels]
    return desc


def _build_kernel(desc: dict) -> gpytorch.kernels.Kernel:
    from lmpcc.models.kernel_forms import KERNEL_FORMS

    t = desc.get("type")
    form = KERNEL_FORMS.get(t) if isinstance(t, str) else None
    if form is None:
        raise CorruptModelFileError(f"model file: unknown kernel type {t!r}")
    cls = getattr(gpytorch.kernels, t)
    dims = desc.get("active_dims")
    kw: dict[str, Any] = {}
    if form.arity == "leaf":
        if dims is not None:
            kw["active_dims"] = tuple(int(i) for i in dims)
        if form.per_dim and desc.get("ard_num_dims") is not None:  # (PeriodicKernel refuses None)
            kw["ard_num_dims"] = int(desc["ard_num_dims"])
        for setting in form.settings:
            kw[setting] = desc[setting] if setting == "nu" else int(desc[setting])
        return cls(**kw)
    kids = desc.get("children") or ([desc["base"]] if "base" in desc else [])  # "base": lmpcc <= 0.1 files
    children = [_build_kernel(c) for c in kids]
    if form.arity == "one":
        if len(children) != 1:
            raise CorruptModelFileError("model file: ScaleKernel needs one base kernel")
        if dims is not None and children[0].active_dims is None:
            kw["active_dims"] = tuple(int(i) for i in dims)
        return cls(children[0], **kw)
    k = cls(*children)
    if dims is not None:
        k.active_dims = torch.tensor(dims, dtype=torch.long)
    return k


def _describe_mean(m: gpytorch.means.Mean) -> dict:
    if type(m) in (gpytorch.means.ZeroMean, gpytorch.means.ConstantMean):
        return {"type": type(m).__name__}
    if type(m) is gpytorch.means.LinearMean:
        return {"type": "LinearMean", "input_size": int(m.weights.shape[-2]), "bias": m.bias is not None}
    raise ValueError(f"save: mean {type(m).__name__} is not supported: use ZeroMean, ConstantMean or LinearMean")


def _build_mean(desc: dict) -> gpytorch.means.Mean:
    t = desc.get("type")
    if t == "ZeroMean":
        return gpytorch.means.ZeroMean()
    if t == "ConstantMean":
        return gpytorch.means.ConstantMean()
    if t == "LinearMean":
        return gpytorch.means.LinearMean(int(desc["input_size"]), bias=bool(desc["bias"]))
    raise CorruptModelFileError(f"model file: unknown mean type {t!r}")


def _describe_likelihood(lik) -> dict:
    """``{"type": name}`` for the Gaussian / Student-t; ``{"type": registered name, "settings": {...}}`` for any
    other registered likelihood (the families of :mod:`lmpcc.models.likelihoods` and user classes)."""
    from lmpcc.models import likelihoods as L

    if type(lik) in (L.GaussianLikelihood, L.StudentTLikelihood):
        return {"type": type(lik).__name__}
    name = L.registered_name(type(lik))
    if name is None:
        raise ValueError(
            f"save: likelihood {type(lik).__name__} is not supported: use a likelihood of lmpcc.models.likelihoods, "
            "derive it from lmpcc.models.FactorizedLikelihood (registered when defined) or call "
            f"lmpcc.models.register_likelihood({type(lik).__name__})"
        )
    settings = lik.constructor_settings() if hasattr(lik, "constructor_settings") else {}
    if not isinstance(settings, dict):
        raise ValueError(f"save: {type(lik).__name__}.constructor_settings() must return a dict; got {settings!r}")
    L.check_plain_settings(settings, f"save: {type(lik).__name__}.constructor_settings()")
    return {"type": name, "settings": settings}


def _build_likelihood(desc: dict | None):
    from lmpcc.models import likelihoods as L

    if desc is None:
        return None
    t = desc.get("type")
    if t == "GaussianLikelihood":
        return L.GaussianLikelihood()
    if t == "StudentTLikelihood":
        # the constraint (and so nu's lower bound) is restored afterwards; start from a value valid for any
        return L.StudentTLikelihood(deg_free=1e3, min_deg_free=1.0)
    if not isinstance(t, str):
        raise CorruptModelFileError(f"model file: likelihood type {t!r} is not a name")
    cls = L.registered_likelihood(t)
    if cls is None:
        short = t.rpartition(".")[2]
        raise ModelMismatchError(
            f"model file: likelihood class {t!r} is not registered in this process: import (or define) {short} "
            "before loading -- subclasses of lmpcc.models.FactorizedLikelihood register themselves when defined, "
            f"others with lmpcc.models.register_likelihood({short}); a model file never supplies code"
        )
    settings = desc.get("settings", {})
    if not isinstance(settings, dict):
        raise CorruptModelFileError(f"model file: likelihood {t!r} settings are not a dict")
    try:
        return cls(**settings)
    except (TypeError, ValueError) as err:
        raise ModelMismatchError(
            f"model file: likelihood {t!r} cannot be rebuilt as {cls.__name__}(**{settings!r}): {err}; its "
            "constructor_settings() must return the constructor arguments that rebuild it"
        ) from err


def _describe_transform(t) -> dict:
    return {"type": "Standardize", "inputs": bool(t.inputs), "outputs": bool(t.outputs), "min_scale": float(t.min_scale)}


def _build_transform(desc: dict):
    from lmpcc.models.transforms import Standardize

    if desc.get("type") != "Standardize":
        raise CorruptModelFileError(f"model file: unknown transform {desc.get('type')!r}")
    return Standardize(inputs=bool(desc["inputs"]), outputs=bool(desc["outputs"]), min_scale=float(desc["min_scale"]))


def _constraints(model: torch.nn.Module) -> dict:
    out = {}
    for path, mod in model.named_modules():
        if isinstance(mod, gpytorch.constraints.Interval) and path.endswith("_constraint"):
            out[path] = {"type": type(mod).__name__, "lower": float(mod.lower_bound.max()),
                         "upper": float(mod.upper_bound.min())}
    return out


def _make_constraint(desc: dict):
    t, lo, hi = desc["type"], float(desc["lower"]), float(desc["upper"])
    c = gpytorch.constraints
    if t == "Positive":
        return c.Positive()
    if t == "GreaterThan":
        return c.GreaterThan(lo)
    if t == "LessThan":
        return c.LessThan(hi)
    if t == "Interval":
        return c.Interval(lo, hi)
    raise CorruptModelFileError(f"model file: unknown constraint type {t!r}")


def _restore_constraints(model: torch.nn.Module, saved: dict) -> None:
    current = _constraints(model)
    if set(current) != set(saved):
        raise CorruptModelFileError(
            f"model file: constraints {sorted(saved)} do not match the rebuilt model's {sorted(current)}"
        )
    modules = dict(model.named_modules())
    for path, desc in saved.items():
        if current[path] == desc:
            continue
        parent_path, _, attr = path.rpartition(".")
        parent = modules[parent_path] if parent_path else model
        new = _make_constraint(desc).to(torch.float64)
        if isinstance(parent, gpytorch.Module) and attr[: -len("_constraint")] in parent._parameters:
            parent.register_constraint(attr[: -len("_constraint")], new, replace=True)
        else:
            setattr(parent, attr, new)


# ---- per-class settings ------------------------------------------------------------------------
def _classes() -> dict[str, type]:
    from lmpcc.models.exact_gp import ExactGP
    from lmpcc.models.laplace_gp import LaplaceGP
    from lmpcc.models.sparse import SVGP, SparseGP
    from lmpcc.models.sparse_student_t import SparseStudentT
    from lmpcc.models.student_t_process import StudentTProcess

    return {c.__name__: c for c in (LaplaceGP, ExactGP, StudentTProcess, SparseGP, SVGP, SparseStudentT)}


def _init_settings(model) -> dict:
    name = type(model).__name__
    if name == "LaplaceGP":
        opts = dataclasses.asdict(model.options)
        opts = {k: (list(v) if isinstance(v, tuple) else v) for k, v in opts.items()}
        return {"options": opts}
    if name == "StudentTProcess":
        return {"jitter": float(model.jitter)}
    if name == "SparseGP":
        return {"method": model.method, "jitter": float(model.jitter), "num_inducing": model.num_inducing}
    if name in ("SVGP", "SparseStudentT"):
        return {"jitter": float(model.jitter), "num_inducing": model.num_inducing}
    return {}


def _construct(cls: type, entry: dict, x: torch.Tensor, y: torch.Tensor):
    name = cls.__name__
    init = entry["init"]
    kernel = _build_kernel(entry["kernel"]).double()
    mean = _build_mean(entry["mean"]).double()
    lik = _build_likelihood(entry["likelihood"])
    transform = _build_transform(entry["transform"])
    d = x.shape[1]
    if name == "LaplaceGP":
        from lmpcc.models.laplace import LaplaceOptions

        opts = dict(init["options"])
        if isinstance(opts.get("start"), list):
            opts["start"] = tuple(opts["start"])
        return cls(x, y, likelihood=lik, covar_module=kernel, mean_module=mean, transform=transform,
                   options=LaplaceOptions(**opts))
    if name == "ExactGP":
        return cls(x, y, likelihood=lik, covar_module=kernel, mean_module=mean, transform=transform)
    if name == "StudentTProcess":
        return cls(x, y, covar_module=kernel, mean_module=mean, transform=transform, jitter=float(init["jitter"]))
    # sparse models: Z and q(u) come from the state; build with cheap placeholders of the right shape
    M = int(init["num_inducing"])
    Z = torch.linspace(-1.0, 1.0, M, dtype=torch.float64)[:, None].expand(M, d).clone()
    kw = dict(likelihood=lik, covar_module=kernel, mean_module=mean, transform=transform,
              inducing_points=Z, jitter=float(init["jitter"]))
    if name == "SparseGP":
        return cls(x, y, method=init["method"], **kw)
    return cls(x, y, init_variational=False, **kw)


# ---- payload ------------------------------------------------------------------------------------
def _entry(model) -> dict:
    classes = _classes()
    name = type(model).__name__
    if classes.get(name) is not type(model):
        raise ValueError(
            f"save: model class {type(model).__name__} is not supported: allowed {', '.join(classes)} "
            "or IndependentMultiOutput"
        )
    lik = getattr(model, "likelihood", None)
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    return {
        "class": name,
        "init": _init_settings(model),
        "kernel": _describe_kernel(model.covar_module),
        "mean": _describe_mean(model.mean_module),
        "likelihood": None if lik is None else _describe_likelihood(lik),
        "transform": _describe_transform(model.transform),
        "constraints": _constraints(model),
        "trainable": {k: bool(p.requires_grad) for k, p in model.named_parameters()},
        "input_dim": int(model.input_dim),
        "num_data": int(model.num_data),
        "train_x": model.train_x.detach().clone(),
        "train_y": model.train_y.detach().clone(),
        "state": state,
        "extra": _extra_state(model),
    }


def _extra_state(model) -> dict:
    # the Laplace warm start: with it, the reloaded model's first mode search starts where the saved one ended
    alpha = getattr(model, "_alpha_last", None) if type(model).__name__ == "LaplaceGP" else None
    return {"alpha_last": alpha.detach().clone()} if isinstance(alpha, torch.Tensor) else {}


def _rebuild(entry: Any, where: str):
    if not isinstance(entry, dict):
        raise CorruptModelFileError(f"model file: {where} is not a model entry")
    need = ("class", "init", "kernel", "mean", "likelihood", "transform", "constraints", "trainable",
            "input_dim", "num_data", "train_x", "train_y", "state", "extra")
    missing = [k for k in need if k not in entry]
    if missing:
        raise CorruptModelFileError(f"model file: {where} lacks the keys {missing}")
    classes = _classes()
    cls = classes.get(entry["class"])
    if cls is None:
        raise ModelMismatchError(f"model file: {where} has unknown model class {entry['class']!r}; known {sorted(classes)}")
    x, y = entry["train_x"], entry["train_y"]
    if not (isinstance(x, torch.Tensor) and isinstance(y, torch.Tensor) and x.ndim == 2 and y.ndim == 1
            and x.shape[0] == y.shape[0] == int(entry["num_data"]) and x.shape[1] == int(entry["input_dim"])):
        raise CorruptModelFileError(f"model file: {where} training data have inconsistent shapes")
    try:
        model = _construct(cls, entry, x, y)
    except (KeyError, TypeError) as err:
        raise CorruptModelFileError(f"model file: {where} settings are incomplete: {err!r}") from err
    _restore_constraints(model, entry["constraints"])
    state = entry["state"]
    if not isinstance(state, dict):
        raise CorruptModelFileError(f"model file: {where} state is not a dict")
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise CorruptModelFileError(f"model file: {where} state: missing keys {missing}, unexpected keys {unexpected}")
    # buffers created empty (transform input statistics) resize on load; everything else must match
    bad = [k for k in own if own[k].numel() and tuple(own[k].shape) != tuple(state[k].shape)]
    if bad:
        raise CorruptModelFileError(
            f"model file: {where} state shapes disagree with the model: "
            + ", ".join(f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in bad)
        )
    # constraint bounds may be infinite; parameters, training data and caches may not
    nonfinite = [k for k, v in state.items()
                 if "_constraint." not in k and isinstance(v, torch.Tensor) and v.is_floating_point()
                 and not bool(torch.isfinite(v).all())]
    if nonfinite:
        raise CorruptModelFileError(f"model file: {where} state: non-finite values in {', '.join(sorted(nonfinite))}")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise CorruptModelFileError(f"model file: {where} state does not load: {err}") from err
    for k, p in model.named_parameters():
        if k in entry["trainable"]:
            p.requires_grad_(bool(entry["trainable"][k]))
    alpha = entry["extra"].get("alpha_last") if isinstance(entry["extra"], dict) else None
    if alpha is not None and hasattr(model, "_alpha_last"):
        model._alpha_last = alpha
    model.eval()
    return model


def _digest(obj: Any, h=None) -> str:
    h = h or hashlib.sha256()
    if isinstance(obj, dict):
        h.update(b"{")
        for k in sorted(obj, key=str):
            h.update(repr(k).encode())
            _digest(obj[k], h)
        h.update(b"}")
    elif isinstance(obj, (list, tuple)):
        h.update(b"[")
        for v in obj:
            _digest(v, h)
        h.update(b"]")
    elif isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(obj, float) and math.isnan(obj):
        h.update(b"nan")
    else:
        h.update(repr(obj).encode())
    return h.hexdigest()


def save(model, path: str | Path, *, context: Any = None) -> Path:
    """Write ``model`` (a supported single-output model or an IndependentMultiOutput) to ``path`` atomically.

    ``context``: plain JSON data (dicts, lists, strings, numbers, None) stored with the model and covered by
    its digest; :func:`load_with_context` returns it. Raises ``ValueError`` for unsupported model classes,
    kernels, means or likelihoods (before writing).
    """
    import lmpcc
    from lmpcc.models.multi_output import IndependentMultiOutput

    if isinstance(model, IndependentMultiOutput):
        body = {"kind": "multi", "names": model.names,
                "models": {n: _entry(m) for n, m in model.items()}}
        cls_name = "IndependentMultiOutput"
    else:
        body = {"kind": "single", "model": _entry(model)}
        cls_name = type(model).__name__
    body["format"] = FORMAT
    body["format_version"] = FORMAT_VERSION
    body["class"] = cls_name
    body["meta"] = {
        "lmpcc": lmpcc.__version__,
        "torch": str(torch.__version__),
        "gpytorch": str(gpytorch.__version__),
        "saved_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    if context is not None:
        body["context"] = context
    payload = {"body": body, "digest": _digest(body)}
    path = Path(path)
    buffer = io.BytesIO()  # torch's zip writer reports a full disk as "unexpected pos": write the bytes ourselves
    torch.save(payload, buffer)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getvalue())
    return path


def _not_loadable(err: BaseException) -> str:
    """One line for torch's refusal of a non-plain-data pickle (its text runs over several paragraphs)."""
    text = str(err)
    m = re.search(r"WeightsUnpickler error: ([^\n]*?\.)(\s|$)", text)
    detail = m.group(1) if m else text.strip().splitlines()[0] if text.strip() else type(err).__name__
    return re.sub(r"\x1b\[[0-9;]*m", "", detail)


def load(path: str | Path, expected: type | None = None):
    """Read a model written by :func:`save`; the model is returned in eval mode.

    Args:
        path: the file.
        expected: optional class the file must hold (e.g. ``LaplaceGP`` or ``IndependentMultiOutput``).

    Raises:
        FileNotFoundError: no such file.
        CorruptModelFileError: unreadable, truncated, altered or inconsistent content.
        ModelMismatchError: another class than ``expected``, or an unknown class.
    """
    model, _, _ = load_with_context(path, expected)
    return model


def load_with_context(path: str | Path, expected: type | None = None) -> tuple[Any, Any, str]:
    """:func:`load` that also returns the ``context`` stored by :func:`save` (None when none was) and the
    file's digest (hex): ``(model, context, digest)``."""
    path = Path(path)
    kind = file_kind(path)
    if kind == "missing":
        raise FileNotFoundError(f"model file {path} does not exist")
    if kind != "file":
        raise CorruptModelFileError(f"model file {path} is not a regular file: it is {kind}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if "weights_only" in str(err) or "WeightsUnpickler" in str(err):
            raise CorruptModelFileError(
                f"model file {path} is not an lmpcc model file: it holds Python objects other than plain data, "
                f"which lmpcc does not load ({_not_loadable(err)})") from None
        raise CorruptModelFileError(f"model file {path} is unreadable (corrupt or truncated): {err}") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, KeyError) as err:
        raise CorruptModelFileError(f"model file {path} is unreadable (corrupt or truncated): {err}") from None
    if not isinstance(payload, dict) or set(payload) != {"body", "digest"} or not isinstance(payload["body"], dict):
        raise CorruptModelFileError(f"model file {path} is not an lmpcc model file (unexpected top-level content)")
    body = payload["body"]
    if body.get("format") != FORMAT:
        raise CorruptModelFileError(f"model file {path}: format {body.get('format')!r}, expected {FORMAT!r}")
    if body.get("format_version") != FORMAT_VERSION:
        raise CorruptModelFileError(
            f"model file {path}: format_version {body.get('format_version')!r}; this lmpcc reads {FORMAT_VERSION}"
        )
    if _digest(body) != payload["digest"]:
        raise CorruptModelFileError(f"model file {path}: content does not match its SHA-256 digest (altered file)")
    cls_name = body.get("class")
    if expected is not None and cls_name != expected.__name__:
        raise ModelMismatchError(f"model file {path} holds a {cls_name}, not a {expected.__name__}")
    context, digest = body.get("context"), str(payload["digest"])
    kind = body.get("kind")
    if kind == "single":
        model = _rebuild(body.get("model"), "model")
        if type(model).__name__ != cls_name:
            raise CorruptModelFileError(f"model file {path}: class {cls_name!r} disagrees with its model entry")
        return model, context, digest
    if kind == "multi":
        from lmpcc.models.multi_output import IndependentMultiOutput

        names, entries = body.get("names"), body.get("models")
        if not isinstance(names, list) or not isinstance(entries, dict) or list(entries) != names:
            raise CorruptModelFileError(f"model file {path}: multi-output names and models disagree")
        multi = IndependentMultiOutput({n: _rebuild(entries[n], f"output {n!r}") for n in names}).eval()
        return multi, context, digest
    raise CorruptModelFileError(f"model file {path}: unknown kind {kind!r}")
