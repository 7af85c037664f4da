"""Parameter dataclasses as data: strict loading from and saving to TOML, YAML or JSON.

Every parameter set in lmpcc is a frozen dataclass. This module gives them one way to become files
and to come back, so that a run is fully described by the files in its output folder:

- :func:`from_dict` builds a dataclass (nested dataclasses included) from a mapping and refuses unknown
  keys, naming the key, the dataclass and the allowed keys;
- :func:`to_dict` is the inverse;
- :func:`load` / :func:`save` pick the format from the file suffix (``.toml``, ``.yaml``/``.yml``,
  ``.json``); :func:`save` writes atomically.

Validation of values belongs to each dataclass's ``__post_init__``; :func:`check_range` gives those
checks one error format: ``ValueError("VehicleParams.mass = -3.0 is invalid: allowed range (0, inf) kg")``.
:func:`check_plausible` is the second tier: a value that is possible in principle but not for the object
the dataclass describes (a 5 kg passenger car) raises :class:`ImplausibleParameterError` naming the field,
the value, the range and the reason; :class:`InconsistentParametersError` is for values that are each
plausible but not together (a track wider than the body). Both are ``ValueError``.

Files are parsed with a nesting limit: no parameter file nests deeper than a few tables, so a file that
nests deeper than :data:`MAX_NESTING` (or contains itself, or expands through YAML aliases to more than
:data:`MAX_VALUES` values) is refused with :class:`NestingDepthError` instead of the parser's own
``RecursionError`` or a hang.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from pathlib import Path
from typing import Any, Mapping, TypeVar

from lmpcc.io import atomic_write_text

T = TypeVar("T")

__all__ = [
    "MAX_NESTING",
    "MAX_VALUES",
    "ImplausibleParameterError",
    "InconsistentParametersError",
    "NestingDepthError",
    "check_plausible",
    "check_range",
    "first_difference",
    "from_dict",
    "load",
    "load_mapping",
    "replace",
    "save",
    "to_dict",
]

MAX_NESTING = 32
"""Deepest nesting of tables and lists a parameter file may have. The deepest lmpcc parameter set nests
three tables (a plant's vehicle's tyre); 32 leaves room for any hand-written file while staying far below
the parsers' recursion limit (about 1000), where TOML, YAML and JSON parsers fail with a RecursionError."""


class ImplausibleParameterError(ValueError):
    """A parameter is possible in principle but outside the range of the object it describes (the
    message names the field, the value, the allowed range and why)."""


class InconsistentParametersError(ValueError):
    """Parameters that are each plausible contradict each other (the message names both and the rule)."""


class NestingDepthError(ValueError):
    """A file or an expression nests deeper than allowed (the message names it, the depth and the limit)."""


def check_range(
    owner: str,
    name: str,
    value: float,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    low_open: bool = True,
    high_open: bool = True,
    unit: str = "",
) -> None:
    """Raise ``ValueError`` naming ``owner.name``, the value and the allowed interval unless it holds.

    ``low_open``/``high_open`` select open or closed ends of the interval. NaN always fails, and so does
    an infinite value unless the interval is closed at that infinite end (``(0, inf)`` refuses ``inf``).
    """
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} = {value!r} is invalid: expected a real number") from None
    ok = not math.isnan(v)
    if ok and math.isinf(v):
        ok = (v > 0 and high == math.inf and not high_open) or (v < 0 and low == -math.inf and not low_open)
    if ok and low > -math.inf:
        ok = v > low if low_open else v >= low
    if ok and high < math.inf:
        ok = v < high if high_open else v <= high
    if not ok:
        lb = "(" if low_open else "["
        rb = ")" if high_open else "]"
        suffix = f" {unit}" if unit else ""
        raise ValueError(
            f"{owner}.{name} = {value!r} is invalid: allowed range {lb}{low:g}, {high:g}{rb}{suffix}"
        )


def check_plausible(
    owner: str,
    name: str,
    value: float,
    low: float,
    high: float,
    *,
    unit: str = "",
    why: str,
) -> None:
    """Raise :class:`ImplausibleParameterError` unless ``low <= value <= high``; ``why`` names what the
    range is for ("a passenger car's mass") and ends the message. Call it after :func:`check_range`, so a
    value that is impossible (negative, NaN) keeps that error."""
    v = float(value)
    if not (low <= v <= high):
        suffix = f" {unit}" if unit else ""
        raise ImplausibleParameterError(
            f"{owner}.{name} = {value!r} is implausible: allowed [{low:g}, {high:g}]{suffix} ({why})"
        )


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _convert(tp: Any, value: Any, where: str) -> Any:
    """Convert a plain value to the annotated field type (nested dataclasses, tuples, floats)."""
    origin = typing.get_origin(tp)
    if _is_dataclass_type(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ValueError(f"{where} = {value!r} is invalid: expected a table of {tp.__name__} fields")
        return from_dict(tp, value, _where=where)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where} = {value!r} is invalid: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ValueError(f"{where} = {value!r} is invalid: expected {len(args)} entries")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        if len(args) == 1:
            return _convert(args[0], value, where)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where} = {value!r} is invalid: expected a real number")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where} = {value!r} is invalid: expected an integer")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where} = {value!r} is invalid: expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{where} = {value!r} is invalid: expected a string")
        return value
    return value


def from_dict(cls: type[T], data: Mapping[str, Any], *, _where: str | None = None) -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys raise ``ValueError`` naming them.

    Missing keys take the dataclass defaults, so a file only needs the values it changes.
    """
    if not _is_dataclass_type(cls):
        raise TypeError(f"{cls!r} is not a dataclass type")
    where = _where or cls.__name__
    if not isinstance(data, Mapping):
        raise ValueError(f"{where}: expected a table of fields, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(
            f"{where}: unknown key(s) {', '.join(map(repr, unknown))}; allowed keys: {', '.join(sorted(fields))}"
        )
    hints = typing.get_type_hints(cls)
    kwargs = {k: _convert(hints.get(k, Any), v, f"{where}.{k}") for k, v in data.items()}
    return cls(**kwargs)


def to_dict(obj: Any) -> dict[str, Any]:
    """Plain nested dict of a dataclass instance (tuples become lists, ready for TOML/YAML/JSON)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v) if f.init}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    if not (dataclasses.is_dataclass(obj) and not isinstance(obj, type)):
        raise TypeError(f"to_dict expects a dataclass instance, got {type(obj).__name__}")
    return plain(obj)


def first_difference(a: Any, b: Any, path: str) -> tuple[str, Any, Any] | None:
    """The first place where two plain-data trees (dicts, lists, numbers, strings) differ, as ``(key path,
    value in a, value in b)`` (a key missing on one side is ``"<absent>"`` there), or None when they agree.
    Numbers agree to a relative 1e-12, so a value that went through JSON and back still matches."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return (f"{path}.{k}", a.get(k, "<absent>"), b.get(k, "<absent>"))
            diff = first_difference(a[k], b[k], f"{path}.{k}")
            if diff is not None:
                return diff
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return (path, a, b)
        for i, (x, y) in enumerate(zip(a, b)):
            diff = first_difference(x, y, f"{path}[{i}]")
            if diff is not None:
                return diff
        return None
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        if not math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=0.0):
            return (path, a, b)
        return None
    return None if a == b else (path, a, b)


def _suffix(path: Path) -> str:
    s = path.suffix.lower()
    if s not in (".toml", ".yaml", ".yml", ".json"):
        raise ValueError(f"config file {str(path)!r}: unsupported suffix {s!r}; allowed: .toml, .yaml, .yml, .json")
    return s


def load(cls: type[T], path: str | Path, *, section: str | None = None) -> T:
    """Load dataclass ``cls`` from a TOML, YAML or JSON file (optionally from one top-level ``section``)."""
    data = load_mapping(path)
    if not isinstance(data, dict):
        raise ValueError(f"config file {str(path)!r}: expected a table of fields, got {type(data).__name__}")
    if section is not None:
        if section not in data:
            raise ValueError(f"config file {str(path)!r} has no section {section!r}")
        data = data[section]
    return from_dict(cls, data)


MAX_VALUES = 100_000
"""Most values (numbers, strings, tables, lists) a parameter file may expand to. YAML aliases let a few
lines stand for billions of values (the "billion laughs"), which every later step -- validation, an error
message that shows the value -- would expand; parameter files hold a few hundred."""


def _data_shape(obj: Any) -> tuple[float, float]:
    """(depth, expanded number of values) of parsed data, without expanding shared parts (YAML aliases)
    twice; a structure that contains itself has infinite depth. Iterative: the data may be deeper than the
    recursion limit."""
    memo: dict[int, tuple[float, float]] = {}
    active: set[int] = set()
    stack: list[tuple[Any, bool]] = [(obj, False)]
    while stack:
        item, done = stack.pop()
        if not isinstance(item, (dict, list, tuple)):
            continue
        key = id(item)
        kids = list(item.values()) if isinstance(item, dict) else list(item)
        if done:
            active.discard(key)
            depth, size = 1.0, 1.0
            for k in kids:
                d, n = memo.get(id(k), (0.0, 1.0)) if isinstance(k, (dict, list, tuple)) else (0.0, 1.0)
                depth, size = max(depth, 1.0 + d), size + n
            memo[key] = (depth, min(size, math.inf))
            continue
        if key in memo:
            continue
        if key in active:
            return math.inf, math.inf
        active.add(key)
        stack.append((item, True))
        for k in kids:
            if isinstance(k, (dict, list, tuple)):
                if id(k) in active:
                    return math.inf, math.inf
                stack.append((k, False))
    return memo.get(id(obj), (0.0, 1.0))


def load_mapping(path: str | Path) -> Any:
    """The parsed content of a TOML, YAML or JSON file; a missing file, text that is not UTF-8 or a syntax
    error (YAML tags included) is a ValueError naming the file, never a traceback. A file nested deeper
    than :data:`MAX_NESTING` is a :class:`NestingDepthError`."""
    path = Path(path)
    s = _suffix(path)
    if not path.is_file():
        raise ValueError(f"config file {str(path)!r} does not exist or is not a file")
    try:
        text = path.read_text()
    except UnicodeDecodeError as exc:
        raise ValueError(f"config file {str(path)!r} is not UTF-8 text ({exc.reason})") from None
    try:
        data = _parse(text, s)
    except RecursionError:
        raise NestingDepthError(
            f"config file {str(path)!r} nests too deep to parse: at most {MAX_NESTING} levels allowed"
        ) from None
    except ValueError as exc:  # TOMLDecodeError and JSONDecodeError are ValueErrors
        raise ValueError(f"config file {str(path)!r} cannot be parsed: {exc}") from None
    depth, size = _data_shape(data)
    if depth > MAX_NESTING:
        what = "contains itself (a YAML alias to an enclosing table)" if math.isinf(depth) else \
            f"nests {depth:.0f} levels deep"
        raise NestingDepthError(
            f"config file {str(path)!r} {what}: at most {MAX_NESTING} levels allowed (parameter files nest a few tables)"
        )
    if size > MAX_VALUES:
        raise NestingDepthError(
            f"config file {str(path)!r} expands to {size:.3g} values (YAML aliases?): at most {MAX_VALUES} allowed"
        )
    return data


def _parse(text: str, suffix: str) -> Any:
    """``text`` parsed by the parser of ``suffix``; syntax errors are ``ValueError``."""
    if suffix == ".toml":
        try:
            import tomllib
        except ModuleNotFoundError:  # Python 3.10
            import tomli as tomllib  # type: ignore[no-redef]
        return tomllib.loads(text)
    if suffix in (".yaml", ".yml"):
        import yaml

        try:
            return yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:  # tags, syntax: one line naming the file
            raise ValueError(str(exc).replace("\n", " ")) from None
    return json.loads(text)


def dumps(obj: Any, fmt: str) -> str:
    """Serialise a dataclass instance as ``toml``, ``yaml`` or ``json`` text."""
    data = to_dict(obj)
    if fmt == "toml":
        import tomli_w

        return tomli_w.dumps(_drop_none(data))
    if fmt in ("yaml", "yml"):
        import yaml

        return yaml.safe_dump(data, sort_keys=False)
    if fmt == "json":
        return json.dumps(data, indent=2) + "\n"
    raise ValueError(f"format = {fmt!r} is invalid: allowed toml, yaml, json")


def _drop_none(d: Any) -> Any:
    # TOML has no null; a missing key means "default", which is what None stands for here.
    if isinstance(d, dict):
        return {k: _drop_none(v) for k, v in d.items() if v is not None}
    if isinstance(d, list):
        return [_drop_none(v) for v in d]
    return d


def save(obj: Any, path: str | Path) -> Path:
    """Write a dataclass instance to ``path`` atomically, in the format given by its suffix."""
    path = Path(path)
    fmt = _suffix(path).lstrip(".")
    atomic_write_text(path, dumps(obj, fmt))
    return path


def replace(obj: T, **changes: Any) -> T:
    """``dataclasses.replace`` that re-runs validation (frozen dataclasses validate in ``__post_init__``)."""
    return dataclasses.replace(obj, **changes)
