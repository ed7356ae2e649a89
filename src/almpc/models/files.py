"""Model files: one ``.npz`` (a zip of ``.npy`` arrays, read with ``allow_pickle=False``).

Layout of a file (schema version :data:`SCHEMA_VERSION`):

    header      uint8 array, UTF-8 JSON (below)
    W0, b0, ..  float64 layer weights ``(out, in)`` and biases ``(out,)``, input to output
    input_mean, input_std (14,), output_mean, output_std (10 discrete | 6 continuous)

Header fields: ``format`` ("almpc-model"), ``schema_version``, ``kind`` ("discrete" |
``continuous``), ``architecture`` (``hidden_sizes``, ``activation`` "elu", ``residual``,
``n_in``, ``n_out``), ``dt`` [s], ``vehicle``, ``input_kind`` ("thrust" | "pwm"),
``position_update`` (discrete only: "euler" | "trapezoid"; absent in older files = "euler"),
``frame`` (discrete only: "world" | "heading", :mod:`almpc.models.heading`; absent = "world"),
``arrays_sha256`` (hash of the arrays, to detect corruption), ``provenance`` (free-form:
data path and content hash, command line, seed, package versions, git commit, date, training
metrics; see :func:`almpc.learning.offline.provenance`).

Files are written atomically (temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import zipfile
from pathlib import Path

import numpy as np

from almpc.io import atomic_path

from .continuous import NA, ContinuousTimeMLP
from .mlp import NY, NZ, DiscreteTimeMLP

SCHEMA_VERSION = 1
FORMAT = "almpc-model"
KINDS = ("discrete", "continuous")
_NORMALIZATION = ("input_mean", "input_std", "output_mean", "output_std")
FILE_MODE = 0o644  # model files are shared artefacts (shipped, copied to robots)


def model_kind(model) -> str:
    if isinstance(model, DiscreteTimeMLP):
        return "discrete"
    if isinstance(model, ContinuousTimeMLP):
        return "continuous"
    raise ValueError(f"model: expected a DiscreteTimeMLP or ContinuousTimeMLP, got {type(model).__name__}")


def model_arrays(model) -> dict[str, np.ndarray]:
    arrays = {}
    for i, (w, b) in enumerate(zip(model.weights, model.biases, strict=True)):
        arrays[f"W{i}"] = np.ascontiguousarray(w, dtype=np.float64)
        arrays[f"b{i}"] = np.ascontiguousarray(b, dtype=np.float64)
    for name in _NORMALIZATION:
        arrays[name] = np.ascontiguousarray(getattr(model, name), dtype=np.float64)
    return arrays


def arrays_digest(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the arrays' names, shapes and float64 bytes, in name order."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name], dtype=np.float64)
        h.update(name.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def make_header(model, provenance: dict | None = None) -> dict:
    kind = model_kind(model)
    return {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "kind": kind,
        "architecture": {
            "hidden_sizes": list(model.hidden_sizes),
            "activation": "elu",
            "residual": bool(getattr(model, "residual", False)),
            "n_in": NZ,
            "n_out": NY if kind == "discrete" else NA,
        },
        "dt": float(model.dt),
        "vehicle": model.vehicle,
        "input_kind": model.input_kind,
        **({"position_update": model.position_update, "frame": model.frame} if kind == "discrete" else {}),
        "arrays_sha256": arrays_digest(model_arrays(model)),
        "provenance": provenance or {},
    }


def save_model(model, path: str | os.PathLike, provenance: dict | None = None) -> Path:
    """Write ``model`` (discrete or continuous) and its provenance to ``path``, atomically."""
    path = Path(path)
    header = make_header(model, provenance)
    arrays = model_arrays(model)
    header_bytes = np.frombuffer(json.dumps(header, indent=1, default=_json_default).encode(), np.uint8)
    with atomic_path(path, FILE_MODE) as tmp, open(tmp, "wb") as f:
        np.savez(f, header=header_bytes, **arrays)
    return path


def read_model_file(path: str | os.PathLike) -> tuple[dict, dict[str, np.ndarray]]:
    """``(header, arrays)`` of a model file, checked for format, schema version and integrity."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file: no such file {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            contents = {name: np.array(data[name]) for name in data.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as err:
        raise ValueError(f"model file {path}: unreadable or corrupted ({err})") from err
    if "header" not in contents:
        raise ValueError(f"model file {path}: not an almpc model file (no header)")
    try:
        header = json.loads(contents.pop("header").tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"model file {path}: corrupted header ({err})") from err
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"model file {path}: format {header.get('format')!r}, expected {FORMAT!r}")
    if header.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"model file {path}: schema_version {header.get('schema_version')!r}, "
                         f"expected {SCHEMA_VERSION} (re-export the model with this almpc version)")
    if arrays_digest(contents) != header.get("arrays_sha256"):
        raise ValueError(f"model file {path}: corrupted (arrays do not match arrays_sha256)")
    return header, contents


def model_from_contents(header: dict, arrays: dict[str, np.ndarray], source: str = "model file"):
    kind = header.get("kind")
    if kind not in KINDS:
        raise ValueError(f"{source}: kind {kind!r}, expected one of {KINDS}")
    n_layers = len(header["architecture"]["hidden_sizes"]) + 1
    try:
        weights = tuple(arrays[f"W{i}"] for i in range(n_layers))
        biases = tuple(arrays[f"b{i}"] for i in range(n_layers))
        norm = {name: arrays[name] for name in _NORMALIZATION}
    except KeyError as err:
        raise ValueError(f"{source}: missing array {err}") from err
    common = dict(weights=weights, biases=biases, **norm, dt=float(header["dt"]),
                  input_kind=header["input_kind"], vehicle=header["vehicle"])
    if kind == "discrete":
        return DiscreteTimeMLP(**common, residual=bool(header["architecture"]["residual"]),
                               position_update=header.get("position_update", "euler"),
                               frame=header.get("frame", "world"))
    return ContinuousTimeMLP(**common)


def check_fits(header: dict, source: str, *, vehicle=None, dt: float | None = None,
               input_kind: str | None = None, kind: str | None = None) -> None:
    """Raise ValueError naming the first field where the model does not fit the caller."""
    if vehicle is not None:
        wanted = vehicle if isinstance(vehicle, str) else vehicle.name
        if header["vehicle"] != wanted:
            raise ValueError(f"{source}: vehicle is {header['vehicle']!r}, the caller flies {wanted!r}")
    if dt is not None and not math.isclose(float(header["dt"]), float(dt), rel_tol=1e-9, abs_tol=1e-12):
        raise ValueError(f"{source}: dt is {header['dt']} s, the caller expects {dt} s")
    if input_kind is not None and header["input_kind"] != input_kind:
        raise ValueError(f"{source}: input_kind is {header['input_kind']!r}, "
                         f"the caller expects {input_kind!r}")
    if kind is not None and header["kind"] != kind:
        raise ValueError(f"{source}: kind is {header['kind']!r}, the caller expects {kind!r}")


def load_model(path: str | os.PathLike, vehicle=None, dt: float | None = None,
               input_kind: str | None = None, kind: str | None = None):
    """Load a model file; refuse (ValueError naming the field) when it does not fit the caller.

    Args:
        vehicle: a :class:`~almpc.systems.vehicles.Vehicle` or its name, or None (any).
        dt: the caller's model step [s], or None. input_kind: "thrust" | "pwm" | None.
        kind: "discrete" | "continuous" | None.

    Returns:
        :class:`DiscreteTimeMLP` or :class:`ContinuousTimeMLP`.
    """
    header, arrays = read_model_file(path)
    source = f"model file {path}"
    check_fits(header, source, vehicle=vehicle, dt=dt, input_kind=input_kind, kind=kind)
    return model_from_contents(header, arrays, source)


def read_header(path: str | os.PathLike) -> dict:
    """The JSON header of a model file (provenance, metrics, architecture)."""
    return read_model_file(path)[0]


def _json_default(obj):
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return str(obj)
