"""A small kernel expression language over named features, e.g. ``"matern52[alpha_front,alpha_rear] + linear[r]"``.

Grammar (whitespace is free)::

    expr    := term ("+" term)*                       sum      -> AdditiveKernel
    term    := factor ("*" factor)*                   product  -> ProductKernel
    factor  := kernel | "(" expr ")"
    kernel  := NAME ["[" feature ("," feature)* "]"]  features -> active_dims (default: all features)

Kernels (ARD over the selected features, gpytorch initial values):

    matern12, matern32, matern52   MaternKernel(nu = 1/2, 3/2, 5/2)
    rbf                             RBFKernel
    rq                              RQKernel
    periodic                        PeriodicKernel (one period and lengthscale per feature)
    linear                          LinearKernel (one variance per feature)
    poly1 ... poly9                 PolynomialKernel(power = 1 ... 9)
    constant                        ConstantKernel (takes no features)

Scales: every summand (a product of factors, or a single kernel) gets one ``ScaleKernel``, except a single
``linear`` or ``constant``, which carry their own variance; so ``"matern52"`` is the paper's
``ScaleKernel(MaternKernel(nu=2.5, ard_num_dims=d))`` and ``"rbf[delta] * periodic[r] + linear"`` is
``ScaleKernel(RBF[delta] * Periodic[r]) + Linear``. A selection of all features in their order is the same as
no selection (no ``active_dims``; the training fast path applies).

:func:`parse` checks the syntax and the feature names without gpytorch; :func:`build` makes the gpytorch
kernel (float64). Errors are ``ValueError`` naming the expression, the position and what is allowed;
parentheses nested deeper than :data:`MAX_DEPTH` are a :class:`KernelDepthError` (the parser, the kernel
builder and gpytorch's kernel tree all recurse once per level), and more than :data:`MAX_KERNELS` kernels a
:class:`KernelSizeError`.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["KERNEL_NAMES", "MAX_DEPTH", "MAX_KERNELS", "KernelDepthError", "KernelExpr", "KernelSizeError", "build",
           "parse"]

MAX_DEPTH = 32
"""Deepest nesting of parentheses in an expression. A sum of products needs one level; 32 is far beyond any
kernel worth fitting and far below Python's recursion limit (about 1000), which the recursive parser, the
builder and gpytorch's nested kernels would otherwise hit with a RecursionError."""


class KernelDepthError(ValueError):
    """A kernel expression nests parentheses deeper than :data:`MAX_DEPTH`."""


MAX_KERNELS = 64
"""Most kernels (names) an expression may hold. Each brings its own hyperparameters (an ARD Matern over d
features d + 1 of them), so 64 kernels are some 500 hyperparameters on a dictionary of 300 points, more than
the data identify; thousands of summands build for seconds and cannot be fitted at all."""


class KernelSizeError(ValueError):
    """A kernel expression holds more than :data:`MAX_KERNELS` kernels."""

_LEAVES = {"matern12": 0.5, "matern32": 1.5, "matern52": 2.5, "rbf": None, "rq": None, "periodic": None,
           "linear": None, "constant": None}
KERNEL_NAMES: tuple[str, ...] = ("matern12", "matern32", "matern52", "rbf", "rq", "periodic", "linear",
                                 "poly1..poly9", "constant")
_SELF_SCALED = ("linear", "constant")
_TOKEN = re.compile(r"\s*(?:([A-Za-z_][A-Za-z_0-9]*)|(.))")


@dataclass(frozen=True)
class KernelExpr:
    """Parsed expression: ``op`` is ``"+"``, ``"*"`` or ``"leaf"``; leaves have ``name`` and ``features``."""

    op: str
    children: tuple["KernelExpr", ...] = ()
    name: str = ""
    features: tuple[str, ...] | None = None

    def __str__(self) -> str:
        if self.op == "leaf":
            return self.name + ("" if self.features is None else f"[{','.join(self.features)}]")
        sep = " + " if self.op == "+" else " * "
        return "(" + sep.join(str(c) for c in self.children) + ")"


def _tokens(text: str) -> list[tuple[str, int]]:
    out, pos = [], 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None or m.end() == pos:
            break
        if m.group(1) or m.group(2):
            out.append((m.group(1) or m.group(2), m.start(1) if m.group(1) else m.start(2)))
        pos = m.end()
    return out


class _Parser:
    def __init__(self, text: str, features: Sequence[str]) -> None:
        self.text, self.features = text, tuple(features)
        self.toks = _tokens(text)
        self.i = 0
        self.depth = 0
        self.kernels = 0

    def fail(self, what: str) -> ValueError:
        pos = self.toks[self.i][1] if self.i < len(self.toks) else len(self.text)
        got = repr(self.toks[self.i][0]) if self.i < len(self.toks) else "the end"
        return ValueError(
            f"kernel expression {self.text!r}: {what}, got {got} at position {pos}. Kernels: "
            f"{', '.join(KERNEL_NAMES)}; operators + and *; features in [a,b]: {', '.join(self.features)}"
        )

    def peek(self) -> str | None:
        return self.toks[self.i][0] if self.i < len(self.toks) else None

    def take(self, tok: str) -> None:
        if self.peek() != tok:
            raise self.fail(f"expected {tok!r}")
        self.i += 1

    def expr(self) -> KernelExpr:
        parts = [self.term()]
        while self.peek() == "+":
            self.i += 1
            parts.append(self.term())
        return parts[0] if len(parts) == 1 else KernelExpr("+", tuple(parts))

    def term(self) -> KernelExpr:
        parts = [self.factor()]
        while self.peek() == "*":
            self.i += 1
            parts.append(self.factor())
        return parts[0] if len(parts) == 1 else KernelExpr("*", tuple(parts))

    def factor(self) -> KernelExpr:
        tok = self.peek()
        if tok == "(":
            if self.depth >= MAX_DEPTH:
                pos = self.toks[self.i][1]
                raise KernelDepthError(
                    f"kernel expression {self.text[:60]!r}{'...' if len(self.text) > 60 else ''}: parentheses "
                    f"nest deeper than {MAX_DEPTH} levels at position {pos}: at most {MAX_DEPTH} allowed"
                )
            self.i += 1
            self.depth += 1
            e = self.expr()
            self.take(")")
            self.depth -= 1
            return e
        if tok is None or not re.fullmatch(r"[A-Za-z_][A-Za-z_0-9]*", tok):
            raise self.fail("expected a kernel name or '('")
        name = tok.lower()
        if name not in _LEAVES and not re.fullmatch(r"poly[1-9]", name):
            raise self.fail(f"unknown kernel {tok!r}")
        self.kernels += 1
        if self.kernels > MAX_KERNELS:
            raise KernelSizeError(
                f"kernel expression {self.text[:60]!r}{'...' if len(self.text) > 60 else ''}: more than {MAX_KERNELS} "
                f"kernels (the {MAX_KERNELS + 1}th at position {self.toks[self.i][1]}): at most {MAX_KERNELS} allowed"
            )
        self.i += 1
        feats = None
        if self.peek() == "[":
            self.i += 1
            feats = [self.feature()]
            while self.peek() == ",":
                self.i += 1
                feats.append(self.feature())
            self.take("]")
            if len(set(feats)) != len(feats):
                raise ValueError(f"kernel expression {self.text!r}: {name}[{','.join(feats)}] repeats a feature")
            if name == "constant":
                raise ValueError(f"kernel expression {self.text!r}: constant takes no features")
        return KernelExpr("leaf", name=name, features=None if feats is None else tuple(feats))

    def feature(self) -> str:
        tok = self.peek()
        if tok not in self.features:
            raise self.fail("expected a feature name")
        self.i += 1
        return tok


def parse(text: str, features: Sequence[str]) -> KernelExpr:
    """Parse ``text`` against the feature names (in the order of the model's inputs)."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"kernel expression {text!r} is invalid: expected e.g. 'matern52' or 'rbf[r] + linear'")
    if not features:
        raise ValueError("kernel expression: no feature names given")
    p = _Parser(text, features)
    e = p.expr()
    if p.peek() is not None:
        raise p.fail("expected '+', '*' or the end")
    return e


def build(text: str | KernelExpr, features: Sequence[str]):
    """The gpytorch kernel (float64) of an expression over inputs whose columns are ``features``."""
    import gpytorch

    e = parse(text, features) if isinstance(text, str) else text
    feats = tuple(features)
    K = gpytorch.kernels

    def leaf(x: KernelExpr):
        sel = feats if x.features is None else x.features
        dims = None if tuple(sel) == feats else tuple(feats.index(f) for f in sel)
        kw = {} if dims is None else {"active_dims": dims}
        n = len(sel)
        if x.name in ("matern12", "matern32", "matern52"):
            return K.MaternKernel(nu=_LEAVES[x.name], ard_num_dims=n, **kw)
        if x.name == "rbf":
            return K.RBFKernel(ard_num_dims=n, **kw)
        if x.name == "rq":
            return K.RQKernel(ard_num_dims=n, **kw)
        if x.name == "periodic":
            return K.PeriodicKernel(ard_num_dims=n, **kw)
        if x.name == "linear":
            return K.LinearKernel(ard_num_dims=n, **kw)
        if x.name == "constant":
            return K.ConstantKernel()
        return K.PolynomialKernel(power=int(x.name[4:]), **kw)

    def raw(x: KernelExpr):
        if x.op == "leaf":
            return leaf(x)
        kids = [raw(c) if c.op != "+" else summed(c) for c in x.children]
        return K.AdditiveKernel(*kids) if x.op == "+" else K.ProductKernel(*kids)

    def scaled(x: KernelExpr):
        if x.op == "leaf" and x.name in _SELF_SCALED:
            return leaf(x)
        return K.ScaleKernel(raw(x))

    def summed(x: KernelExpr):
        if x.op == "+":
            return K.AdditiveKernel(*[summed(c) if c.op == "+" else scaled(c) for c in x.children])
        return scaled(x)

    return summed(e).double()
