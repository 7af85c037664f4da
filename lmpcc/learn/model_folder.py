"""The model folder ``lmpcc train`` writes and :class:`~lmpcc.learn.mismatch_model.MismatchModel` reads.

Files:

- ``model.pt``: the fitted :class:`~lmpcc.models.IndependentMultiOutput` (one model per channel, named by
  channel) written by :func:`lmpcc.models.persistence.save` (training data, settings, state, digest);
- ``model.json``: format, model kind, kernel, feature names, vehicle parameters, target options, fit
  records, per channel the training rows (indices into ``train.parquet``) and file names, and ``digests``
  (SHA-256 of ``model.pt``, ``train.parquet`` and each posterior file). ``model.pt`` holds a copy of the rest
  of ``model.json``: :func:`read_model_folder` refuses a folder whose ``model.json`` was edited (say
  ``spec.model``, ``params.mass`` or ``features.names``) or whose files come from another model, naming the
  key or file that differs (format version 2; folders of version 1 are read with the checks model.pt alone
  allows: model class and input size);
- ``train.parquet``: the training :class:`~lmpcc.data.dataset.MismatchDataset` (all rows of the selected runs;
  provenance);
- ``<channel>.posterior.json``: the frozen :class:`~lmpcc.models.Posterior` (a, C, inputs, kernel, transform)
  for the CasADi export without torch.

``lmpcc train`` adds its ``summary.json`` (:mod:`lmpcc.learn.pipeline`).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lmpcc import config
from lmpcc.data.dataset import MismatchDataset
from lmpcc.data.features import FeatureSpec
from lmpcc.data.targets import TARGET_NAMES, TargetOptions
from lmpcc.io import write_json
from lmpcc.learn.spec import TrainSpec
from lmpcc.vehicle.params import VehicleParams

if TYPE_CHECKING:
    from lmpcc.learn.mismatch_model import MismatchModel

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "MODEL_JSON_KEYS",
    "MODEL_JSON_KEYS_V2",
    "READ_VERSIONS",
    "check_model_json",
    "read_model_folder",
    "write_model_folder",
]

FORMAT = "lmpcc-mismatch-model"
FORMAT_VERSION = 2
READ_VERSIONS = (1, 2)
"""Versions of model.json this lmpcc reads: 2 binds model.json to model.pt (module docstring), 1 did not."""


def write_model_folder(model: MismatchModel, out: Path) -> None:
    """The folder's files in ``out``; model.json last, with the digests of the others, and model.pt with a
    copy of model.json's content, so that each of the two vouches for the other (:func:`read_model_folder`)."""
    from lmpcc.io import plain_json
    from lmpcc.models import IndependentMultiOutput
    from lmpcc.models.persistence import save as save_model

    model.train_set.save(out / "train.parquet")
    chans: dict[str, Any] = {}
    posts = model.posteriors()
    for name in model.models:
        write_json(out / f"{name}.posterior.json", posts[name].to_state())
        chans[name] = {"rows": model.rows[name].tolist(), "posterior": f"{name}.posterior.json"}
    meta = plain_json({
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "model_file": "model.pt",
        "spec": asdict(model.spec),
        "params": config.to_dict(model.params),
        "features": model.feature_spec.to_dict(),
        "target_options": asdict(model.target_options),
        "channels": chans,
        "records": model.records,
    })
    save_model(IndependentMultiOutput(dict(model.models)), out / "model.pt", context={"model_json": meta})
    files = ["model.pt", "train.parquet", *(info["posterior"] for info in chans.values())]
    write_json(out / "model.json", {**meta, "digests": {f: _sha256(out / f) for f in files}})


def _read_model_json(path: Path) -> dict[str, Any]:
    """``path/model.json`` parsed, or the error that names why it is not one lmpcc wrote."""
    from lmpcc.io import file_kind
    from lmpcc.models.persistence import ModelFileError

    meta_file = path / "model.json"
    kind = file_kind(meta_file)
    if kind == "missing":
        raise FileNotFoundError(f"model directory {str(path)!r} has no model.json (not written by lmpcc train)")
    if kind != "file":
        raise ModelFileError(f"{str(meta_file)!r} is not a regular file: it is {kind}")
    if meta_file.stat().st_size > MAX_MODEL_JSON_BYTES:
        raise ModelFileError(f"{str(meta_file)!r} is invalid: {meta_file.stat().st_size} bytes, more than "
                             f"{MAX_MODEL_JSON_BYTES} (not a model.json written by lmpcc train)")
    try:
        return json.loads(meta_file.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{str(meta_file)!r} is not valid JSON: {exc}") from None


def read_model_folder(path: str | Path) -> dict[str, Any]:
    """The fields of a :class:`MismatchModel` from a folder written by :func:`write_model_folder`.

    ``model.json`` is checked against its schema first (:func:`check_model_json`) and the model's
    parameters must be finite: a bad file raises :class:`lmpcc.models.persistence.ModelFileError`
    naming the key."""
    from lmpcc.io import file_kind
    from lmpcc.models import IndependentMultiOutput
    from lmpcc.models.persistence import ModelFileError, load_with_context

    path = Path(path)
    meta_file = path / "model.json"
    meta = _read_model_json(path)
    spec, params, fspec, topt = check_model_json(meta, str(meta_file))
    for name in ["train.parquet", meta["model_file"], *(i["posterior"] for i in meta["channels"].values())]:
        kind = file_kind(path / name)
        if kind not in ("file", "missing"):
            raise ModelFileError(f"{str(path / name)!r} is not a regular file: it is {kind}")
    train_set = MismatchDataset.load(path / "train.parquet")
    multi, context, _ = load_with_context(path / meta["model_file"], expected=IndependentMultiOutput)
    if meta["version"] >= 2:
        _check_bound(path, meta, context)
    else:
        _check_legacy(path, meta, spec, fspec, multi)
    if list(multi.names) != list(meta["channels"]):
        raise ModelFileError(
            f"{str(path)!r}: model.pt holds outputs {multi.names}, model.json key 'channels' lists "
            f"{list(meta['channels'])}"
        )
    models = {name: m.eval() for name, m in multi.items()}
    for name, m in models.items():
        for key, value in m.named_parameters():
            if not bool(value.isfinite().all()):
                raise ModelFileError(f"{str(path)!r}: channel {name!r} parameter {key!r} is not finite")
        _check_likelihood(m, spec, f"{str(path)!r}: channel {name!r}")
    rows = {name: np.asarray(info["rows"], dtype=np.int64) for name, info in meta["channels"].items()}
    n = len(train_set)
    for name, r in rows.items():
        if r.size and (r.min() < 0 or r.max() >= n):
            raise ModelFileError(
                f"{str(meta_file)!r}: key 'channels.{name}.rows' indexes rows outside train.parquet (0..{n - 1})"
            )
    return {"models": models, "spec": spec, "params": params, "feature_spec": fspec, "target_options": topt,
            "train_set": train_set, "rows": rows, "records": meta["records"]}


def _check_likelihood(model: Any, spec: TrainSpec, where: str) -> None:
    """A loaded LaplaceGP's likelihood must be the family ``spec.likelihood`` names (model.json and model.pt agree)."""
    from lmpcc.models import LaplaceGP
    from lmpcc.models.likelihoods import LIKELIHOOD_FAMILIES
    from lmpcc.models.persistence import ModelFileError

    if isinstance(model, LaplaceGP) and spec.likelihood in LIKELIHOOD_FAMILIES:
        want = LIKELIHOOD_FAMILIES[spec.likelihood]
        if type(model.likelihood) is not want:
            raise ModelFileError(
                f"{where} has a {type(model.likelihood).__name__} but model.json key 'spec.likelihood' is "
                f"{spec.likelihood!r} ({want.__name__})"
            )


_OPTIONAL_SPEC_KEYS = {"likelihood", "prior"}
"""``spec`` keys that model.json files written before they existed lack (their default applies)."""


MAX_MODEL_JSON_BYTES = 256 << 20
"""A model.json larger than this is not one lmpcc wrote (a 5000-point dictionary is a few MB)."""


def _sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _check_bound(path: Path, meta: dict[str, Any], context: Any) -> None:
    """Version 2: every file has the digest model.json records, and model.json is the one model.pt was saved
    with; otherwise :class:`~lmpcc.models.persistence.CorruptModelFileError` naming the file or the key."""
    from lmpcc.models.persistence import CorruptModelFileError

    files = {"train.parquet", meta["model_file"], *(info["posterior"] for info in meta["channels"].values())}
    if set(meta["digests"]) != files:
        raise CorruptModelFileError(
            f"{str(path / 'model.json')!r}: key 'digests' lists {sorted(meta['digests'])}, expected the model's "
            f"files {sorted(files)}: model.json was edited; retrain, or restore the model.json lmpcc train wrote")
    for name, want in meta["digests"].items():
        got = _sha256(path / name) if (path / name).is_file() else None
        if got != want:
            what = "is missing" if got is None else f"has SHA-256 {got[:12]}..., model.json records {str(want)[:12]}..."
            raise CorruptModelFileError(
                f"{str(path / name)!r} is not the file this model was saved with: it {what} (a file of another "
                "model, or an altered one); retrain, or restore the folder as lmpcc train wrote it")
    bound = context.get("model_json") if isinstance(context, dict) else None
    if not isinstance(bound, dict):
        raise CorruptModelFileError(f"{str(path / meta['model_file'])!r} holds no copy of model.json (not saved by "
                                    "lmpcc train with model.json format version 2)")
    mine = {k: v for k, v in meta.items() if k != "digests"}
    diff = config.first_difference(mine, bound, "model.json")
    if diff is not None:
        key, have, saved = diff
        raise CorruptModelFileError(
            f"{str(path / 'model.json')!r}: {key[len('model.json.'):] or key} = {have!r} differs from what "
            f"{meta['model_file']} was saved with ({saved!r}): model.json was edited or belongs to another "
            "model; retrain, or restore the model.json lmpcc train wrote")


_MODEL_CLASSES = {"stp": "LaplaceGP", "gp": "ExactGP", "tp": "StudentTProcess", "sgpr": "SparseGP",
                  "svgp-t": "SparseStudentT"}


def _check_legacy(path: Path, meta: dict[str, Any], spec: TrainSpec, fspec: FeatureSpec, multi: Any) -> None:
    """Version 1 (model.json not bound to model.pt): what model.pt itself tells, its model class and input
    size, must agree with model.json."""
    from lmpcc.models.persistence import CorruptModelFileError

    for name, m in multi.items():
        if type(m).__name__ != _MODEL_CLASSES[spec.model]:
            raise CorruptModelFileError(
                f"{str(path / 'model.json')!r}: spec.model = {spec.model!r} but {meta['model_file']} holds a "
                f"{type(m).__name__} for channel {name!r} (expected {_MODEL_CLASSES[spec.model]})")
        if int(m.input_dim) != fspec.dim:
            raise CorruptModelFileError(
                f"{str(path / 'model.json')!r}: features lists {fspec.dim} names but {meta['model_file']}'s "
                f"channel {name!r} takes {int(m.input_dim)} inputs")


MODEL_JSON_KEYS: dict[str, type | tuple[type, ...]] = {
    "format": str,
    "version": int,
    "model_file": str,
    "spec": dict,
    "params": dict,
    "features": dict,
    "target_options": dict,
    "channels": dict,
    "records": dict,
}
"""The keys of ``model.json`` and their JSON types (every key required, no other allowed; version 2 adds
``digests``, :data:`MODEL_JSON_KEYS_V2`)."""


MODEL_JSON_KEYS_V2: dict[str, type | tuple[type, ...]] = {**MODEL_JSON_KEYS, "digests": dict}


def _finite_numbers(obj: Any, where: str) -> None:
    from lmpcc.models.persistence import ModelFileError

    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return
    if isinstance(obj, (int, float)):
        if not np.isfinite(obj):
            raise ModelFileError(f"{where} = {obj!r} is invalid: expected a finite number")
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            _finite_numbers(v, f"{where}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _finite_numbers(v, f"{where}[{i}]")


def _key_error(where: str, key: str, what: str) -> Exception:
    from lmpcc.models.persistence import ModelFileError

    return ModelFileError(f"{where}: key {key!r} {what}")


def _check_top_level(meta: Any, where: str) -> None:
    """The top-level keys: format and version, no unknown or missing key, their JSON types, the file names
    and the digests, and every number finite."""
    from lmpcc.models.persistence import ModelFileError

    if not isinstance(meta, dict):
        raise ModelFileError(f"{where}: expected a JSON object, got {type(meta).__name__}")
    fmt, version = meta.get("format"), meta.get("version")
    if isinstance(fmt, str) and isinstance(version, int) and (fmt != FORMAT or version not in READ_VERSIONS):
        raise _key_error(where, "format", f"= {fmt!r} version {version!r} is invalid: this lmpcc reads "
                         f"{FORMAT} versions {', '.join(map(str, READ_VERSIONS))}")
    keys = MODEL_JSON_KEYS_V2 if version == 2 else MODEL_JSON_KEYS
    unknown = sorted(set(meta) - set(keys))
    if unknown:
        raise _key_error(where, unknown[0], f"is unknown (allowed: {', '.join(keys)})")
    missing = [k for k in keys if k not in meta]
    if missing:
        raise _key_error(where, missing[0], "is missing")
    for key, tp in keys.items():
        if isinstance(meta[key], bool) or not isinstance(meta[key], tp):
            raise _key_error(where, key, f"= {meta[key]!r} has the wrong type: expected {tp.__name__}")
    if meta["format"] != FORMAT or meta["version"] not in READ_VERSIONS:
        raise _key_error(where, "format", f"= {meta['format']!r} version {meta['version']!r} is invalid: this "
                         f"lmpcc reads {FORMAT} versions {', '.join(map(str, READ_VERSIONS))}")
    for name, digest in meta.get("digests", {}).items():
        if Path(name).name != name or name in ("", ".", "..") or not isinstance(digest, str):
            raise _key_error(where, f"digests.{name}",
                             "is invalid: a file name in the model folder and its SHA-256 (hex)")
    if Path(meta["model_file"]).name != meta["model_file"] or meta["model_file"] in ("", ".", ".."):
        raise _key_error(where, "model_file", f"= {meta['model_file']!r} is invalid: a file name in the model folder")
    _finite_numbers({k: meta[k] for k in ("spec", "params", "features", "target_options", "records")}, "model.json")


def _section(where: str, key: str, cls: type, data: dict) -> Any:
    """The dataclass ``cls`` from the section ``key`` of model.json: no unknown or missing field, valid values."""
    from dataclasses import fields

    names = {f.name for f in fields(cls)}
    extra = sorted(set(data) - names)
    if extra:
        raise _key_error(where, f"{key}.{extra[0]}", f"is unknown (allowed: {', '.join(sorted(names))})")
    absent = sorted(names - set(data) - (_OPTIONAL_SPEC_KEYS if cls is TrainSpec else set()))
    if absent:
        raise _key_error(where, f"{key}.{absent[0]}", "is missing")
    try:
        if cls is TrainSpec:
            # model folders from before MAP-II were fitted by ML-II
            data = {"prior": "none", **data, "channels": tuple(data.get("channels", TARGET_NAMES))}
            return TrainSpec(**data)
        if cls is VehicleParams:
            return config.from_dict(VehicleParams, data)
        if cls is FeatureSpec:
            return FeatureSpec.from_dict(data)
        return cls(**data)
    except (TypeError, ValueError, KeyError) as exc:
        raise _key_error(where, key, f"is invalid: {exc}") from None


def _check_channels_and_records(meta: dict[str, Any], spec: TrainSpec, where: str) -> None:
    """``channels``: known names, each ``{rows, posterior}``, the spec's channels in its order; ``records``:
    objects whose hyperparameters are finite."""
    for name, info in meta["channels"].items():
        key = f"channels.{name}"
        if name not in TARGET_NAMES:
            raise _key_error(where, key, f"is unknown (allowed: {', '.join(TARGET_NAMES)})")
        if not isinstance(info, dict) or set(info) != {"rows", "posterior"}:
            raise _key_error(where, key, "is invalid: expected {'rows': [...], 'posterior': FILE}")
        rows = info["rows"]
        if not isinstance(rows, list) or not all(isinstance(r, int) and not isinstance(r, bool) for r in rows):
            raise _key_error(where, f"{key}.rows", "has the wrong type: expected a list of integers")
        if not isinstance(info["posterior"], str):
            raise _key_error(where, f"{key}.posterior", "has the wrong type: expected a file name")
    if list(meta["channels"]) != list(spec.channels):
        raise _key_error(where, "channels",
                         f"lists {list(meta['channels'])} but 'spec.channels' is {list(spec.channels)}")
    for name, rec in meta["records"].items():
        if not isinstance(rec, dict):
            raise _key_error(where, f"records.{name}", "has the wrong type: expected an object")
        if "calibration" in rec:
            from lmpcc.learn.calibration import ChannelCalibration

            try:
                ChannelCalibration.from_dict(rec["calibration"], where=f"records.{name}.calibration")
            except ValueError as err:
                raise _key_error(where, f"records.{name}.calibration", f"is invalid: {err}") from None
        hp = rec.get("hyperparameters", {})
        if not isinstance(hp, dict):
            raise _key_error(where, f"records.{name}.hyperparameters", "has the wrong type: expected an object")
        for k, v in hp.items():
            vals = v if isinstance(v, list) else [v]
            if any(x is None for x in vals):  # write_json stores NaN / inf as null
                raise _key_error(where, f"records.{name}.hyperparameters.{k}", "is not finite (null)")


def check_model_json(meta: Any,
                     where: str = "model.json") -> tuple[TrainSpec, VehicleParams, FeatureSpec, TargetOptions]:
    """Check ``model.json`` content against :data:`MODEL_JSON_KEYS` and the dataclasses it describes;
    return (spec, vehicle params, feature spec, target options). Raises
    :class:`lmpcc.models.persistence.ModelFileError` naming the key: unknown or missing keys, wrong
    types, non-finite numbers (hyperparameters included), an unsupported format or version."""
    _check_top_level(meta, where)
    spec = _section(where, "spec", TrainSpec, meta["spec"])
    params = _section(where, "params", VehicleParams, meta["params"])
    fspec = _section(where, "features", FeatureSpec, meta["features"])
    topt = _section(where, "target_options", TargetOptions, meta["target_options"])
    _check_channels_and_records(meta, spec, where)
    return spec, params, fspec, topt
