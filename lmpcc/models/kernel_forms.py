"""Frozen kernels and means: ONE registry from each gpytorch class to its numpy and CasADi form.

A trained gpytorch kernel tree (``ScaleKernel``, ``AdditiveKernel`` / ``ProductKernel`` built by ``+`` and
``*``, ``active_dims`` anywhere) is frozen into a :class:`KernelSpec` tree: the class name, its constrained
hyperparameter values as numpy arrays, its ``active_dims`` and its children. Each class has one
:class:`KernelForm` in :data:`KERNEL_FORMS`, whose ``evaluate`` is written once against a *pair backend*
(:class:`Pairs`), so the same formula gives

- a numpy matrix K(U, Z) (M, q) (:class:`NumpyCross`), or its diagonal k(z, z) (:class:`NumpyDiag`);
- a CasADi column K(U, z) (M x 1) of a symbolic query z with U constant (:class:`SymbolicCross`, given the
  ``casadi`` module as ``ops``), or the scalar k(z, z) (:class:`SymbolicDiag`).

A backend offers, for the input columns currently in view (``active_dims`` compose: a child's indices are
into its parent's view), ``diff(i)`` = u_i - z_i, ``prod(i)`` = u_i z_i, ``ones()`` and the elementwise
``exp, sqrt, sin``. The forms (d2 = sum_i ((u_i - z_i) / l_i)^2, l broadcast when shared):

    RBFKernel          exp(-d2 / 2)
    MaternKernel       nu = 1/2: exp(-r);  3/2: (1 + sqrt3 r) exp(-sqrt3 r);  5/2: (1 + sqrt5 r + 5 r^2/3) exp(-sqrt5 r),
                       r = sqrt(d2 + 1e-12) off the diagonal (the floor keeps CasADi derivatives finite at r = 0)
    RQKernel           (1 + d2 / (2 alpha))^-alpha
    PeriodicKernel     exp(-2 sum_i sin^2(pi (u_i - z_i) / p_i) / l_i)
    LinearKernel       sum_i v_i u_i z_i
    PolynomialKernel   (sum_i u_i z_i + c)^power
    ConstantKernel     c
    ScaleKernel        s k_base            (the base is evaluated by ``forward``: gpytorch applies only the
                                            ScaleKernel's active_dims, which it copies from the base)
    AdditiveKernel     sum_j k_j           ProductKernel   prod_j k_j

Stationary kernels are exactly 1 (times their scales) on the diagonal. Means (:data:`MEAN_FORMS`) freeze
to an affine function m(z) = c + w^T z: ``ZeroMean`` (0), ``ConstantMean`` (c), ``LinearMean`` (w, bias).

``freeze`` functions read gpytorch modules by attribute only, so this module imports neither torch nor
casadi; :func:`lmpcc.models.kernels.kernel_spec` and :mod:`lmpcc.models.persistence` use the same
registry on the torch side, :mod:`lmpcc.export` on the CasADi side.
"""

from __future__ import annotations

import abc

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

__all__ = [
    "KERNEL_FORMS",
    "MEAN_FORMS",
    "KernelForm",
    "KernelSpec",
    "MeanForm",
    "NUMPY_OPS",
    "NumpyCross",
    "NumpyDiag",
    "Pairs",
    "SymbolicCross",
    "SymbolicDiag",
    "evaluate",
    "freeze_kernel",
    "freeze_mean",
    "stationary_spec",
    "supported_kernels",
    "supported_means",
]

NUMPY_OPS = SimpleNamespace(exp=np.exp, sqrt=np.sqrt, sin=np.sin, cos=np.cos)

D2_EPS = 1e-12
"""Added under the square root of the Matérn distance off the diagonal: the derivative of sqrt at 0 is
infinite, which gives NaN gradients in CasADi when a query coincides with a training input."""


# ---- the frozen tree ------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class KernelSpec:
    """A frozen kernel: gpytorch class name, constrained hyperparameters, active_dims and children.

    Attributes:
        type: the gpytorch class name, a key of :data:`KERNEL_FORMS` (e.g. ``"MaternKernel"``).
        params: hyperparameter values (numpy float arrays, or plain numbers for settings like ``nu``).
        children: sub-kernels (one for ScaleKernel, several for Additive/ProductKernel).
        active_dims: input columns (indices into the parent's view) this kernel uses; ``None`` for all.
        input_dim: number of columns of the inputs the tree is evaluated on (root only; 0 = unchecked).
    """

    type: str
    params: Mapping[str, Any] = field(default_factory=dict)
    children: tuple["KernelSpec", ...] = ()
    active_dims: tuple[int, ...] | None = None
    input_dim: int = 0

    def __post_init__(self) -> None:
        if self.type not in KERNEL_FORMS:
            raise ValueError(
                f"KernelSpec.type = {self.type!r} is unsupported: allowed {', '.join(supported_kernels())}"
            )
        form = KERNEL_FORMS[self.type]
        params = {}
        for k, v in dict(self.params).items():
            if k in form.settings:
                params[k] = v
            else:
                a = np.asarray(v, dtype=float).reshape(-1)
                if a.size == 0 or not np.all(np.isfinite(a)):
                    raise ValueError(f"KernelSpec({self.type}).{k} = {a!r} is invalid: need finite values")
                params[k] = a
        missing = [k for k in form.params + form.settings if k not in params]
        if missing:
            raise ValueError(f"KernelSpec({self.type}) lacks the parameters {missing}")
        object.__setattr__(self, "params", params)
        object.__setattr__(self, "children", tuple(self.children))
        n = {"leaf": (0, 0), "one": (1, 1), "many": (1, 10**9)}[form.arity]
        if not n[0] <= len(self.children) <= n[1]:
            raise ValueError(f"KernelSpec({self.type}) takes {form.arity} children; got {len(self.children)}")
        if self.active_dims is not None:
            dims = tuple(int(i) for i in self.active_dims)
            if not dims or min(dims) < 0:
                raise ValueError(f"KernelSpec({self.type}).active_dims = {dims!r} is invalid: need indices >= 0")
            object.__setattr__(self, "active_dims", dims)
        if self.input_dim:
            _check_dims(self, int(self.input_dim))

    # ---- evaluation --------------------------------------------------------------------------------
    def matrix(self, U: np.ndarray, Z: np.ndarray) -> np.ndarray:
        """K(U, Z) (M, q) in numpy."""
        return evaluate(self, NumpyCross(np.atleast_2d(U), np.atleast_2d(Z)))

    def diag(self, Z: np.ndarray) -> np.ndarray:
        """k(z, z) (q,) in numpy."""
        Z = np.atleast_2d(Z)
        return np.broadcast_to(evaluate(self, NumpyDiag(Z)), (Z.shape[0],)).astype(float)

    # ---- description ---------------------------------------------------------------------------------
    def to_state(self) -> dict[str, Any]:
        """Plain nested dict (lists and numbers): JSON-ready."""
        return {
            "type": self.type,
            "params": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.params.items()},
            "children": [c.to_state() for c in self.children],
            "active_dims": None if self.active_dims is None else list(self.active_dims),
            "input_dim": int(self.input_dim),
        }

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> "KernelSpec":
        """Inverse of :meth:`to_state`; also reads the single-kernel form ``{kind, lengthscale, outputscale}``
        of lmpcc <= 0.1 posteriors."""
        if "kind" in state:
            return stationary_spec(str(state["kind"]), state["lengthscale"], float(state["outputscale"]))
        return cls(
            type=str(state["type"]),
            params=dict(state.get("params", {})),
            children=tuple(cls.from_state(c) for c in state.get("children", [])),
            active_dims=None if state.get("active_dims") is None else tuple(state["active_dims"]),
            input_dim=int(state.get("input_dim", 0)),
        )

    @property
    def kind(self) -> str:
        """Short name of a ``ScaleKernel(MaternKernel | RBFKernel)`` without active_dims (``matern52``, ``rbf``,
        ...; the lmpcc <= 0.1 kernel kinds), else the tree as text (``str``)."""
        if self.type == "ScaleKernel" and self.active_dims is None:
            base = self.children[0]
            if base.type == "RBFKernel":
                return "rbf"
            if base.type == "MaternKernel":
                return {0.5: "matern12", 1.5: "matern32", 2.5: "matern52"}[float(base.params["nu"])]
        return str(self)

    def __str__(self) -> str:
        form = KERNEL_FORMS[self.type]
        dims = "" if self.active_dims is None else f"[{','.join(map(str, self.active_dims))}]"
        if form.arity == "many":
            sep = " + " if self.type == "AdditiveKernel" else " * "
            return f"({sep.join(str(c) for c in self.children)}){dims}"
        if form.arity == "one":
            return f"Scale({self.children[0]}){dims}"
        extra = f"(nu={self.params['nu']})" if "nu" in self.params else ""
        return f"{self.type.removesuffix('Kernel')}{extra}{dims}"

    def __repr__(self) -> str:
        return f"KernelSpec<{self}>"


def _check_dims(spec: KernelSpec, width: int, called: bool = True) -> None:
    """Active dims in range and per-dimension parameters of size 1 or the view width, recursively."""
    if called and spec.active_dims is not None:
        bad = [i for i in spec.active_dims if i >= width]
        if bad:
            raise ValueError(
                f"{spec.type}.active_dims = {list(spec.active_dims)} is invalid: the inputs there have {width} columns"
            )
        width = len(spec.active_dims)
    form = KERNEL_FORMS[spec.type]
    for k in form.per_dim:
        size = spec.params[k].size
        if size not in (1, width):
            raise ValueError(
                f"{spec.type}.{k} has {size} values but the kernel sees {width} input columns "
                "(ard_num_dims must equal the number of active dims)"
            )
    for c in spec.children:
        _check_dims(c, width, called=spec.type != "ScaleKernel")


# ---- pair backends --------------------------------------------------------------------------------
class Pairs(abc.ABC):
    """Pairwise quantities of two input sets over the columns in view (see the module docstring); each
    backend (numpy cross / diagonal, CasADi cross / diagonal) implements the three primitives."""

    diagonal = False

    def __init__(self, dims: Sequence[int], ops: Any) -> None:
        self.dims = tuple(dims)
        self.ops = ops

    @property
    def width(self) -> int:
        return len(self.dims)

    def select(self, active_dims: Sequence[int]) -> "Pairs":
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new.dims = tuple(self.dims[i] for i in active_dims)
        return new

    @abc.abstractmethod
    def diff(self, i: int) -> Any:
        """u_i - z_i over the pairs."""

    @abc.abstractmethod
    def prod(self, i: int) -> Any:
        """u_i z_i over the pairs."""

    @abc.abstractmethod
    def ones(self) -> Any:
        """A ones array / expression shaped like the pairs."""


class NumpyCross(Pairs):
    """U (M, d) against Z (q, d): every quantity is an (M, q) array."""

    def __init__(self, U: np.ndarray, Z: np.ndarray) -> None:
        super().__init__(range(U.shape[1]), NUMPY_OPS)
        self.U, self.Z = np.asarray(U, dtype=float), np.asarray(Z, dtype=float)

    def diff(self, i: int) -> np.ndarray:
        c = self.dims[i]
        return self.U[:, c, None] - self.Z[None, :, c]

    def prod(self, i: int) -> np.ndarray:
        c = self.dims[i]
        return self.U[:, c, None] * self.Z[None, :, c]

    def ones(self) -> np.ndarray:
        return np.ones((self.U.shape[0], self.Z.shape[0]))


class NumpyDiag(Pairs):
    """Z (q, d) against itself, elementwise: every quantity is a (q,) array."""

    diagonal = True

    def __init__(self, Z: np.ndarray) -> None:
        super().__init__(range(Z.shape[1]), NUMPY_OPS)
        self.Z = np.asarray(Z, dtype=float)

    def diff(self, i: int) -> np.ndarray:
        return np.zeros(self.Z.shape[0])

    def prod(self, i: int) -> np.ndarray:
        c = self.dims[i]
        return self.Z[:, c] * self.Z[:, c]

    def ones(self) -> np.ndarray:
        return np.ones(self.Z.shape[0])


class SymbolicCross(Pairs):
    """Constant U (M, d) against a CasADi column z (d x 1); ``ops`` is the ``casadi`` module. (M x 1) columns."""

    def __init__(self, U: np.ndarray, z: Any, ops: Any) -> None:
        super().__init__(range(U.shape[1]), ops)
        self.U, self.z = np.asarray(U, dtype=float), z

    def diff(self, i: int) -> Any:
        c = self.dims[i]
        return self.ops.DM(self.U[:, c]) - self.z[c]

    def prod(self, i: int) -> Any:
        c = self.dims[i]
        return self.ops.DM(self.U[:, c]) * self.z[c]

    def ones(self) -> Any:
        return self.ops.DM.ones(self.U.shape[0], 1)


class SymbolicDiag(Pairs):
    """A CasADi column z against itself: scalars."""

    diagonal = True

    def __init__(self, z: Any, ops: Any) -> None:
        super().__init__(range(int(z.shape[0])), ops)
        self.z = z

    def diff(self, i: int) -> Any:
        return 0.0

    def prod(self, i: int) -> Any:
        c = self.dims[i]
        return self.z[c] * self.z[c]

    def ones(self) -> Any:
        return 1.0


# ---- the forms ------------------------------------------------------------------------------------
def _per_dim(v: np.ndarray, i: int) -> float:
    return float(v[0] if v.size == 1 else v[i])


def _d2(spec: KernelSpec, P: Pairs) -> Any:
    ls = spec.params["lengthscale"]
    total = 0.0
    for i in range(P.width):
        t = P.diff(i) / _per_dim(ls, i)
        total = total + t * t
    return total


def _rbf(spec, P, ev):
    if P.diagonal:
        return P.ones()
    return P.ops.exp(-0.5 * _d2(spec, P))


def _matern(spec, P, ev):
    if P.diagonal:
        return P.ones()
    d2 = _d2(spec, P)
    r = P.ops.sqrt(d2 + D2_EPS)
    nu = float(spec.params["nu"])
    if nu == 0.5:
        return P.ops.exp(-r)
    if nu == 1.5:
        s = math.sqrt(3.0) * r
        return (1.0 + s) * P.ops.exp(-s)
    s = math.sqrt(5.0) * r
    return (1.0 + s + 5.0 / 3.0 * d2) * P.ops.exp(-s)


def _rq(spec, P, ev):
    if P.diagonal:
        return P.ones()
    a = float(spec.params["alpha"][0])
    return (1.0 + _d2(spec, P) / (2.0 * a)) ** (-a)


def _periodic(spec, P, ev):
    if P.diagonal:
        return P.ones()
    ls, per = spec.params["lengthscale"], spec.params["period_length"]
    total = 0.0
    for i in range(P.width):
        s = P.ops.sin(math.pi * P.diff(i) / _per_dim(per, i))
        total = total + s * s / _per_dim(ls, i)
    return P.ops.exp(-2.0 * total)


def _linear(spec, P, ev):
    v = spec.params["variance"]
    total = 0.0
    for i in range(P.width):
        total = total + _per_dim(v, i) * P.prod(i)
    return total


def _dot(P: Pairs) -> Any:
    total = 0.0
    for i in range(P.width):
        total = total + P.prod(i)
    return total


def _polynomial(spec, P, ev):
    return (_dot(P) + float(spec.params["offset"][0])) ** int(spec.params["power"])


def _constant(spec, P, ev):
    return float(spec.params["constant"][0]) * P.ones()


def _scale(spec, P, ev):
    return float(spec.params["outputscale"][0]) * ev(spec.children[0], P, False)


def _additive(spec, P, ev):
    total = ev(spec.children[0], P, True)
    for c in spec.children[1:]:
        total = total + ev(c, P, True)
    return total


def _product(spec, P, ev):
    total = ev(spec.children[0], P, True)
    for c in spec.children[1:]:
        total = total * ev(c, P, True)
    return total


def _value(module: Any, name: str) -> np.ndarray:
    return np.asarray(getattr(module, name).detach().cpu().numpy(), dtype=float).reshape(-1)


@dataclass(frozen=True)
class KernelForm:
    """One gpytorch kernel class: how to freeze it, evaluate it, and rebuild it.

    Attributes:
        name: the gpytorch class name (``gpytorch.kernels.<name>``).
        arity: ``"leaf"``, ``"one"`` (ScaleKernel) or ``"many"`` (Additive/ProductKernel).
        params: constrained hyperparameters read from the module (attribute names).
        per_dim: those of ``params`` that are per input column (size 1 or the view width).
        settings: non-trainable constructor settings kept as plain values (``nu``, ``power``).
        evaluate: ``evaluate(spec, pairs, ev)`` -> the kernel over ``pairs``; ``ev(child, pairs, called)``
            evaluates a child (``called``: apply the child's own active_dims).
        check: optional extra validation of a module (raises ``ValueError``).
    """

    name: str
    arity: str
    params: tuple[str, ...]
    per_dim: tuple[str, ...]
    settings: tuple[str, ...]
    evaluate: Callable[[KernelSpec, Pairs, Callable], Any]
    check: Callable[[Any], None] | None = None


def _check_matern(k: Any) -> None:
    if float(k.nu) not in (0.5, 1.5, 2.5):
        raise ValueError(f"MaternKernel nu = {float(k.nu)} is unsupported: allowed 0.5, 1.5, 2.5")


def _check_power(k: Any) -> None:
    p = k.power
    if not float(p).is_integer() or int(p) < 0:
        raise ValueError(f"PolynomialKernel power = {p!r} is unsupported: allowed integers >= 0")


KERNEL_FORMS: dict[str, KernelForm] = {
    f.name: f
    for f in (
        KernelForm("RBFKernel", "leaf", ("lengthscale",), ("lengthscale",), (), _rbf),
        KernelForm("MaternKernel", "leaf", ("lengthscale",), ("lengthscale",), ("nu",), _matern, _check_matern),
        KernelForm("RQKernel", "leaf", ("lengthscale", "alpha"), ("lengthscale",), (), _rq),
        KernelForm("PeriodicKernel", "leaf", ("lengthscale", "period_length"), ("lengthscale", "period_length"),
                   (), _periodic),
        KernelForm("LinearKernel", "leaf", ("variance",), ("variance",), (), _linear),
        KernelForm("PolynomialKernel", "leaf", ("offset",), (), ("power",), _polynomial, _check_power),
        KernelForm("ConstantKernel", "leaf", ("constant",), (), (), _constant),
        KernelForm("ScaleKernel", "one", ("outputscale",), (), (), _scale),
        KernelForm("AdditiveKernel", "many", (), (), (), _additive),
        KernelForm("ProductKernel", "many", (), (), (), _product),
    )
}


def supported_kernels() -> tuple[str, ...]:
    return tuple(KERNEL_FORMS)


def evaluate(spec: KernelSpec, pairs: Pairs) -> Any:
    """The kernel tree over a pair backend (numpy (M, q) / (q,), or CasADi (M x 1) / scalar)."""

    def ev(node: KernelSpec, P: Pairs, called: bool) -> Any:
        if called and node.active_dims is not None:
            P = P.select(node.active_dims)
        return KERNEL_FORMS[node.type].evaluate(node, P, ev)

    return ev(spec, pairs, True)


def _children(module: Any, form: KernelForm) -> list:
    if form.arity == "one":
        return [module.base_kernel]
    if form.arity == "many":
        return list(module.kernels)
    return []


def freeze_kernel(module: Any, input_dim: int, is_class: Callable[[Any, str], bool]) -> KernelSpec:
    """Freeze a gpytorch kernel tree into a :class:`KernelSpec` for inputs of ``input_dim`` columns.

    ``is_class(module, name)`` tells whether ``module`` is exactly ``gpytorch.kernels.<name>`` (the torch
    side supplies it, so that this module does not import gpytorch; subclasses, which may change the
    formula, are refused).

    Raises:
        ValueError: a class outside :data:`KERNEL_FORMS` (naming it and the supported ones), a batched
            kernel, unsupported settings, or parameters that do not fit the input columns.
    """

    def walk(k: Any, where: str) -> KernelSpec:
        name = type(k).__name__
        form = KERNEL_FORMS.get(name)
        if form is None or not is_class(k, name):
            raise ValueError(
                f"kernel {name} (at {where}) is unsupported by the posterior and CasADi export: "
                f"supported are {', '.join(supported_kernels())} (gpytorch.kernels, any tree of them)"
            )
        if len(getattr(k, "batch_shape", ())):
            raise ValueError(f"kernel {name} (at {where}) has batch_shape {tuple(k.batch_shape)}: only unbatched kernels")
        if form.check is not None:
            form.check(k)
        params: dict[str, Any] = {p: _value(k, p) for p in form.params}
        for s in form.settings:
            params[s] = float(getattr(k, s)) if s == "nu" else int(getattr(k, s))
        ad = getattr(k, "active_dims", None)
        dims = None if ad is None else tuple(int(i) for i in np.asarray(ad.detach().cpu().numpy()).reshape(-1))
        kids = [walk(c, f"{where}.{i}" if form.arity == "many" else f"{where}.base_kernel")
                for i, c in enumerate(_children(k, form))]
        return KernelSpec(name, params, tuple(kids), dims)

    spec = walk(module, "covar_module")
    return KernelSpec(spec.type, spec.params, spec.children, spec.active_dims, input_dim=int(input_dim))


def stationary_spec(kind: str, lengthscale: Any, outputscale: float) -> KernelSpec:
    """``ScaleKernel(MaternKernel | RBFKernel)`` from the short names rbf, matern12, matern32, matern52."""
    nus = {"matern12": 0.5, "matern32": 1.5, "matern52": 2.5}
    ls = np.asarray(lengthscale, dtype=float).reshape(-1)
    if kind == "rbf":
        base = KernelSpec("RBFKernel", {"lengthscale": ls})
    elif kind in nus:
        base = KernelSpec("MaternKernel", {"lengthscale": ls, "nu": nus[kind]})
    else:
        raise ValueError(f"kernel kind = {kind!r} is invalid: allowed rbf, matern12, matern32, matern52")
    if np.any(ls <= 0):
        raise ValueError(f"lengthscale = {ls!r} is invalid: need positive values")
    if not (math.isfinite(outputscale) and outputscale > 0):
        raise ValueError(f"outputscale = {outputscale!r} is invalid: allowed (0, inf)")
    return KernelSpec("ScaleKernel", {"outputscale": [float(outputscale)]}, (base,), input_dim=int(ls.size))


# ---- means ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MeanForm:
    """One gpytorch mean class frozen to the affine m(z) = constant + weights^T z (standardised z)."""

    name: str
    freeze: Callable[[Any, int], tuple[float, np.ndarray | None]]


def _zero_mean(m: Any, d: int):
    return 0.0, None


def _constant_mean(m: Any, d: int):
    return float(_value(m, "constant")[0]), None


def _linear_mean(m: Any, d: int):
    w = _value(m, "weights")
    if w.size != d:
        raise ValueError(f"LinearMean has {w.size} weights but the inputs have {d} columns")
    b = getattr(m, "bias", None)
    return (0.0 if b is None else float(_value(m, "bias")[0])), w


MEAN_FORMS: dict[str, MeanForm] = {
    f.name: f for f in (MeanForm("ZeroMean", _zero_mean), MeanForm("ConstantMean", _constant_mean),
                        MeanForm("LinearMean", _linear_mean))
}


def supported_means() -> tuple[str, ...]:
    return tuple(MEAN_FORMS)


def freeze_mean(module: Any, input_dim: int, is_class: Callable[[Any, str], bool]) -> tuple[float, np.ndarray | None]:
    """(constant, weights or None) of a supported gpytorch mean; ``ValueError`` naming any other."""
    name = type(module).__name__
    form = MEAN_FORMS.get(name)
    if form is None or not is_class(module, name):
        raise ValueError(
            f"mean_module {name} cannot be exported: the posterior supports {', '.join(supported_means())}"
        )
    if len(getattr(module, "batch_shape", ())):
        raise ValueError(f"mean_module {name} has batch_shape {tuple(module.batch_shape)}: only unbatched means")
    return form.freeze(module, int(input_dim))
