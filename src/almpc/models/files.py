"""Model files: one ``.npz`` (a zip of ``.npy`` arrays, read with ``allow_pickle=False``).

Layout of a file (schema version :data:`SCHEMA_VERSION`):

    header      uint8 array, UTF-8 JSON (below)
    W0, b0, ..  float64 layer weights ``(out, in)`` and biases ``(out,)``, input to output
    input_mean, input_std (14,), output_mean, output_std (10 discrete | 6 continuous)
    sha256      uint8 array, the ASCII hex SHA-256 of the header's bytes and every array
                (:func:`file_digest`): editing any byte of the header (``dt``, ``vehicle``, ...) or
                of a weight makes the file refuse to load

Header fields: ``format`` ("almpc-model"), ``schema_version``, ``kind`` ("discrete" |
``continuous`` | ``residual_physics`` | ``lstm`` | ``history_mlp``: the two before the last are baselines
of the field, the last the discrete model with a history of rates and inputs
(:mod:`~almpc.models.history_mlp`: the arrays of "discrete", ``architecture.history``, ``n_in`` 14 + 7k),
:mod:`~almpc.models.residual_physics` (same arrays as "discrete"; ``architecture.physics``
"nominal_rk4") and :mod:`~almpc.models.lstm` (arrays ``lstm_W_ih``, ``lstm_W_hh``, ``lstm_b_ih``,
``lstm_b_hh``, the head ``W0``, ``b0`` and the normalisation; ``architecture.history``, activation
"lstm", one hidden size)), ``architecture`` (``hidden_sizes``, ``activation`` "elu", ``residual``,
``n_in``, ``n_out``), ``dt`` [s], ``vehicle``, ``input_kind`` ("thrust" | "pwm"),
``position_update`` (discrete only: "euler" | "trapezoid"; absent in older files = "euler"),
``frame`` (discrete only: "world" | "heading", :mod:`almpc.models.heading`; absent = "world"),
``arrays_sha256`` (hash of the arrays alone: tells a changed weight from a changed header),
``provenance`` (free-form: data path and content hash, command line, seed, package versions, git
commit, date, training metrics, the data-cleaning report; see :func:`almpc.learning.provenance`).

Loading refuses (ValueError naming the file and what is wrong, one line): an unreadable or
truncated zip, a changed header or weight, missing or unexpected arrays, non-float64 or
non-finite weights (naming the array), invalid header fields. :func:`check_model_fits` checks a
model against the flight that will use it (vehicle, input kind, step, kind).

Schema 1 files (whose hash covered the arrays only) are refused with a pointer to
:func:`restamp_model_file`, which rewrites them as schema 2 with the arrays bitwise unchanged.
Files are written atomically (temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np

from almpc.io import atomic_path

from .continuous import NA, ContinuousTimeMLP
from .history_mlp import HistoryMLP, history_width
from .input_map import check_input_map
from .lstm import LSTMDynamics
from .mlp import INPUT_KINDS, NY, NZ, DiscreteTimeMLP
from .residual_physics import PHYSICS, ResidualPhysicsMLP

SCHEMA_VERSION = 2
FORMAT = "almpc-model"
# "residual_physics" (models/residual_physics.py) and "lstm" (models/lstm.py): baselines of the field.
KINDS = ("discrete", "continuous", "residual_physics", "lstm", "history_mlp")
_NORMALIZATION = ("input_mean", "input_std", "output_mean", "output_std")
_LSTM_ARRAYS = {"lstm_W_ih": "W_ih", "lstm_W_hh": "W_hh", "lstm_b_ih": "b_ih", "lstm_b_hh": "b_hh",
                "W0": "W_out", "b0": "b_out"}  # file member -> LSTMDynamics field
_DIGEST = "sha256"  # the file-level digest member
_DIGEST_TAG = b"almpc-model file digest v2\n"
FILE_MODE = 0o644  # model files are shared artefacts (shipped, copied to robots)
_INPUT_MEANING = {"thrust": "rotor thrusts [N]", "pwm": "Crazyflie motor PWM 0..65535"}


def model_kind(model) -> str:
    if isinstance(model, DiscreteTimeMLP):
        return "discrete"
    if isinstance(model, ContinuousTimeMLP):
        return "continuous"
    if isinstance(model, ResidualPhysicsMLP):
        return "residual_physics"
    if isinstance(model, LSTMDynamics):
        return "lstm"
    if isinstance(model, HistoryMLP):
        return "history_mlp"
    raise ValueError(f"model: expected a DiscreteTimeMLP, ContinuousTimeMLP, ResidualPhysicsMLP, "
                     f"LSTMDynamics or HistoryMLP, got {type(model).__name__}")


def model_arrays(model) -> dict[str, np.ndarray]:
    arrays = {}
    if isinstance(model, LSTMDynamics):
        for member, field in (*_LSTM_ARRAYS.items(), *((n, n) for n in _NORMALIZATION)):
            arrays[member] = np.ascontiguousarray(getattr(model, field), dtype=np.float64)
        return arrays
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


def file_digest(header_bytes: bytes, arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 of a file's content: the header's raw bytes, then each array (name, dtype, shape,
    bytes) in name order. Any changed byte of the header or of an array changes it."""
    h = hashlib.sha256(_DIGEST_TAG)
    h.update(len(header_bytes).to_bytes(8, "little"))
    h.update(header_bytes)
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"\n{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _architecture(model, kind: str) -> dict:
    arch = {"hidden_sizes": list(model.hidden_sizes), "activation": "lstm" if kind == "lstm" else "elu",
            "residual": bool(getattr(model, "residual", kind in ("residual_physics", "lstm", "history_mlp"))),
            "n_in": history_width(model.history) if kind == "history_mlp" else NZ,
            "n_out": NA if kind == "continuous" else NY}
    if kind == "residual_physics":
        arch["physics"] = PHYSICS
    if kind in ("lstm", "history_mlp"):
        arch["history"] = int(model.history)
    return arch


def make_header(model, provenance: dict | None = None) -> dict:
    kind = model_kind(model)
    return {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "kind": kind,
        "architecture": _architecture(model, kind),
        "dt": float(model.dt),
        "vehicle": model.vehicle,
        "input_kind": model.input_kind,
        **({"position_update": model.position_update, "frame": model.frame} if kind == "discrete" else {}),
        # written only when not the default: files of the normalised form keep their headers
        **({"quaternion_output": model.quaternion_output}
           if kind == "discrete" and model.quaternion_output != "normalised" else {}),
        # written only when there is one: files of PWM-input models keep their headers
        **({"input_map": model.input_map.to_dict()} if getattr(model, "input_map", None) is not None else {}),
        "arrays_sha256": arrays_digest(model_arrays(model)),
        "provenance": provenance or {},
    }


def save_model(model, path: str | os.PathLike, provenance: dict | None = None) -> Path:
    """Write ``model`` (discrete or continuous) and its provenance to ``path``, atomically.

    Refuses (ValueError naming the array) a model with non-finite weights or normalisation.
    """
    arrays = model_arrays(model)
    _check_finite(arrays, "model")
    return _write_model_file(Path(path), make_header(model, provenance), arrays)


def _write_model_file(path: Path, header: dict, arrays: dict[str, np.ndarray]) -> Path:
    """The raw writer: header JSON, the arrays as given, and the digest of both."""
    header_bytes = json.dumps(header, indent=1, default=_json_default).encode()
    digest = file_digest(header_bytes, arrays)
    with atomic_path(path, FILE_MODE) as tmp, open(tmp, "wb") as f:
        np.savez(f, header=np.frombuffer(header_bytes, np.uint8), **arrays,
                 **{_DIGEST: np.frombuffer(digest.encode(), np.uint8)})
    return path


def _read_members(path: Path) -> dict[str, np.ndarray]:
    """Every member of the zip as an array. Whatever goes wrong parsing a damaged file (zip
    structure, CRC, npy headers, shapes) is one ValueError, never a traceback."""
    if not path.is_file():
        raise FileNotFoundError(f"model file: no such file {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: np.array(data[name]) for name in data.files}
    except Exception as err:  # noqa: BLE001 - a damaged file can fail in many ways inside zipfile/numpy
        raise ValueError(f"model file {path}: unreadable or corrupted "
                         f"({type(err).__name__}: {_one_line(err)})") from err


def read_model_file(path: str | os.PathLike) -> tuple[dict, dict[str, np.ndarray]]:
    """``(header, arrays)`` of a model file, checked for format, schema, integrity and validity."""
    path = Path(path)
    source = f"model file {path}"
    contents = _read_members(path)
    raw_header = contents.pop("header", None)
    if raw_header is None or raw_header.dtype != np.uint8 or raw_header.ndim != 1:
        raise ValueError(f"{source}: not an almpc model file (no uint8 header array)")
    header_bytes = raw_header.tobytes()
    try:
        header = json.loads(header_bytes.decode())
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise ValueError(f"{source}: corrupted header ({_one_line(err)})") from err
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        got = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise ValueError(f"{source}: format {got!r}, expected {FORMAT!r}")
    version = header.get("schema_version")
    if version == 1:
        raise ValueError(f"{source}: schema_version 1 (its hash does not cover the header), expected "
                         f"{SCHEMA_VERSION}: re-stamp it with almpc.models.files.restamp_model_file(path)")
    if version != SCHEMA_VERSION:
        raise ValueError(f"{source}: schema_version {version!r}, "
                         f"expected {SCHEMA_VERSION} (re-export the model with this almpc version)")
    stored = contents.pop(_DIGEST, None)
    _check_digest(source, header, header_bytes, contents, stored)
    _check_header(source, header)
    _check_array_set(source, header, contents)
    if arrays_digest(contents) != header.get("arrays_sha256"):  # written inconsistent (not by save_model)
        raise ValueError(f"{source}: header arrays_sha256 does not match the arrays; expected the hash "
                         f"of the arrays it was written with")
    _check_finite(contents, source)
    return header, contents


def _check_digest(source, header, header_bytes, arrays, stored) -> None:
    if stored is None or stored.dtype != np.uint8:
        raise ValueError(f"{source}: corrupted (no {_DIGEST} digest array)")
    if stored.tobytes().decode("ascii", "replace") == file_digest(header_bytes, arrays):
        return
    if any(a.dtype != np.float64 for a in arrays.values()) or \
            arrays_digest(arrays) != header.get("arrays_sha256"):
        raise ValueError(f"{source}: corrupted weights (the arrays do not match the file's {_DIGEST})")
    raise ValueError(f"{source}: header changed after it was written (does not match the file's "
                     f"{_DIGEST}); expected the header written with the weights")


def _check_header(source: str, header: dict) -> None:
    """Header fields a model needs, with their types and ranges (one ValueError naming the field)."""
    kind = header.get("kind")
    if kind not in KINDS:
        raise ValueError(f"{source}: kind {kind!r}, expected one of {KINDS}")
    arch = header.get("architecture")
    hidden = arch.get("hidden_sizes") if isinstance(arch, dict) else None
    if not (isinstance(hidden, list) and hidden and all(type(h) is int and h >= 1 for h in hidden)):
        raise ValueError(f"{source}: architecture.hidden_sizes {hidden!r}, "
                         f"expected a list of positive integers")
    if not isinstance(arch.get("residual"), bool):
        raise ValueError(f"{source}: architecture.residual {arch.get('residual')!r}, expected true or false")
    if kind == "lstm" and (len(hidden) != 1 or type(arch.get("history")) is not int or arch["history"] < 1):
        raise ValueError(f"{source}: architecture hidden_sizes {hidden!r}, history {arch.get('history')!r}; "
                         f"expected one hidden size and an integer history >= 1 for an lstm model")
    if kind == "history_mlp" and (type(arch.get("history")) is not int or arch["history"] < 1):
        raise ValueError(f"{source}: architecture.history {arch.get('history')!r}, expected an integer >= 1 "
                         f"for a history_mlp model")
    if kind == "residual_physics" and arch.get("physics") != PHYSICS:
        raise ValueError(f"{source}: architecture.physics {arch.get('physics')!r}, expected {PHYSICS!r}")
    dt = header.get("dt")
    if not (isinstance(dt, int | float) and not isinstance(dt, bool) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"{source}: dt {dt!r}, expected a finite step > 0 s")
    if not isinstance(header.get("vehicle"), str):
        raise ValueError(f"{source}: vehicle {header.get('vehicle')!r}, expected a vehicle name")
    if header.get("input_kind") not in INPUT_KINDS:
        raise ValueError(f"{source}: input_kind {header.get('input_kind')!r}, expected one of {INPUT_KINDS}")


def _check_array_set(source: str, header: dict, arrays: dict[str, np.ndarray]) -> None:
    n_layers = len(header["architecture"]["hidden_sizes"]) + 1
    expected = {f"{p}{i}" for p in "Wb" for i in range(n_layers)} | set(_NORMALIZATION)
    if header.get("kind") == "lstm":
        expected = set(_LSTM_ARRAYS) | set(_NORMALIZATION)
    missing = sorted(expected - set(arrays))
    if missing:
        raise ValueError(f"{source}: missing arrays {missing} (architecture has {n_layers} layers)")
    extra = sorted(set(arrays) - expected)
    if extra:
        raise ValueError(f"{source}: unexpected arrays {extra}, expected only {sorted(expected)}")
    for name, a in arrays.items():
        if a.dtype != np.float64:
            raise ValueError(f"{source}: array {name} has dtype {a.dtype}, expected float64")


def _check_finite(arrays: dict[str, np.ndarray], source: str) -> None:
    for name in sorted(arrays):
        bad = int(np.size(arrays[name]) - np.count_nonzero(np.isfinite(arrays[name])))
        if bad:
            raise ValueError(f"{source}: array {name} has {bad} non-finite values (NaN/inf), "
                             f"expected finite weights")


def model_from_contents(header: dict, arrays: dict[str, np.ndarray], source: str = "model file"):
    kind = header.get("kind")
    if kind not in KINDS:
        raise ValueError(f"{source}: kind {kind!r}, expected one of {KINDS}")
    if kind == "lstm":
        return _lstm_from_contents(header, arrays, source)
    n_layers = len(header["architecture"]["hidden_sizes"]) + 1
    try:
        weights = tuple(arrays[f"W{i}"] for i in range(n_layers))
        biases = tuple(arrays[f"b{i}"] for i in range(n_layers))
        norm = {name: arrays[name] for name in _NORMALIZATION}
    except KeyError as err:
        raise ValueError(f"{source}: missing array {err}") from err
    common = dict(weights=weights, biases=biases, **norm, dt=float(header["dt"]),
                  input_kind=header["input_kind"], vehicle=header["vehicle"],
                  input_map=header.get("input_map"))
    try:
        if kind == "discrete":
            model = DiscreteTimeMLP(**common, residual=bool(header["architecture"]["residual"]),
                                    position_update=header.get("position_update", "euler"),
                                    frame=header.get("frame", "world"),
                                    quaternion_output=header.get("quaternion_output", "normalised"))
        elif kind == "residual_physics":
            model = ResidualPhysicsMLP(**common)
        elif kind == "history_mlp":
            model = HistoryMLP(**common, history=header["architecture"]["history"])
        else:
            model = ContinuousTimeMLP(**common)
    except ValueError as err:  # shapes, std > 0, position_update, frame: say which file
        raise ValueError(f"{source}: {err}") from err
    if list(model.hidden_sizes) != list(header["architecture"]["hidden_sizes"]):
        raise ValueError(f"{source}: architecture.hidden_sizes {header['architecture']['hidden_sizes']}, "
                         f"expected the weights' {list(model.hidden_sizes)}")
    return model


def _lstm_from_contents(header: dict, arrays: dict[str, np.ndarray], source: str) -> LSTMDynamics:
    try:
        fields = {field: arrays[member] for member, field in _LSTM_ARRAYS.items()}
        fields |= {name: arrays[name] for name in _NORMALIZATION}
    except KeyError as err:
        raise ValueError(f"{source}: missing array {err}") from err
    try:
        model = LSTMDynamics(**fields, dt=float(header["dt"]), history=header["architecture"]["history"],
                             input_kind=header["input_kind"], vehicle=header["vehicle"],
                             input_map=header.get("input_map"))
    except ValueError as err:
        raise ValueError(f"{source}: {err}") from err
    if list(model.hidden_sizes) != list(header["architecture"]["hidden_sizes"]):
        raise ValueError(f"{source}: architecture.hidden_sizes {header['architecture']['hidden_sizes']}, "
                         f"expected the weights' {list(model.hidden_sizes)}")
    return model


def _fields(model_or_header) -> dict:
    """``vehicle, input_kind, dt, kind`` of a model or of a model file's header."""
    if isinstance(model_or_header, dict):
        return {k: model_or_header.get(k) for k in ("vehicle", "input_kind", "dt", "kind")}
    return {"vehicle": model_or_header.vehicle, "input_kind": model_or_header.input_kind,
            "dt": float(model_or_header.dt), "kind": model_kind(model_or_header)}


def model_mismatches(model_or_header, *, vehicle=None, input_kind: str | None = None,
                     dt: float | None = None, control_dt: float | None = None,
                     kind: str | None = None) -> list[str]:
    """Every way the model does not fit the caller, as ``"field: model ..., flight ..."`` strings.

    ``vehicle``: a :class:`~almpc.systems.vehicles.Vehicle` or its name; ``dt``: the exact model
    step the caller expects [s] (relative tolerance 1e-9); ``control_dt``: the caller's control
    period [s], of which the model step must be a whole multiple; None skips a check.
    """
    m = _fields(model_or_header)
    out = []
    if vehicle is not None:
        wanted = vehicle if isinstance(vehicle, str) else vehicle.name
        if m["vehicle"] != wanted:
            out.append(f"vehicle: model {m['vehicle']!r}, flight {wanted!r}")
    if input_kind is not None and m["input_kind"] != input_kind:
        out.append(f"input_kind: model {m['input_kind']!r} ({_INPUT_MEANING.get(m['input_kind'], '?')}), "
                   f"flight {input_kind!r} ({_INPUT_MEANING.get(input_kind, '?')})")
    if dt is not None and not math.isclose(float(m["dt"]), float(dt), rel_tol=1e-9, abs_tol=1e-12):
        out.append(f"dt: model {m['dt']} s, flight {dt} s")
    if control_dt is not None:
        ratio = float(m["dt"]) / float(control_dt)
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
            out.append(f"dt: model {m['dt']} s, flight control period {control_dt} s "
                       f"(expected a whole multiple of it)")
    if kind is not None and m["kind"] != kind:
        out.append(f"kind: model {m['kind']!r}, flight {kind!r}")
    return out


def check_model_fits(model_or_header, vehicle, *, control_dt: float | None = None,
                     input_kind: str | None = "thrust", kind: str | None = "discrete",
                     source: str = "model") -> None:
    """Refuse a model that cannot fly ``vehicle``: one ValueError naming every mismatch, both sides.

    Args:
        model_or_header: a :class:`DiscreteTimeMLP`/:class:`ContinuousTimeMLP` or a file's header.
        vehicle: the flight's :class:`~almpc.systems.vehicles.Vehicle` or its name.
        control_dt: the loop's control period [s]; the model step must be a whole multiple (None: skip).
        input_kind: what the controllers send: "thrust" (rotor thrusts [N], every MPC here); None: skip.
        kind: "discrete" (the MPC's model); None: skip.
        source: how the model is named in the message (e.g. ``"model file m.npz"``).

    Example: a Crazyflie PWM model on paper250 raises ``model does not fit the flight: vehicle:
    model 'crazyflie', flight 'paper250'; input_kind: model 'pwm' (...), flight 'thrust' (...)``.
    """
    problems = model_mismatches(model_or_header, vehicle=vehicle, input_kind=input_kind,
                                control_dt=control_dt, kind=kind)
    q_out = (model_or_header.get("quaternion_output", "normalised") if isinstance(model_or_header, dict)
             else getattr(model_or_header, "quaternion_output", "normalised"))
    if q_out != "normalised":  # the MPC's Jacobians, the UT and the online learner assume a unit q'
        problems.append(f"quaternion_output: model {q_out!r} (non-unit quaternion), flight 'normalised' "
                        f"(the controllers assume a unit quaternion)")
    imap = (model_or_header.get("input_map") if isinstance(model_or_header, dict)
            else getattr(model_or_header, "input_map", None))
    if imap is not None and check_input_map(imap).motor_state:  # the MPC carries no motor-filter state
        problems.append("input_map: model takes a motor-state estimate (delayed, lagged thrusts), flight "
                        "sends the commanded thrusts (the model is prediction-only)")
    if problems:
        raise ValueError(f"{source} does not fit the flight: {'; '.join(problems)}")


def check_fits(header: dict, source: str, *, vehicle=None, dt: float | None = None,
               input_kind: str | None = None, kind: str | None = None,
               control_dt: float | None = None) -> None:
    """Raise one ValueError naming every field where the model does not fit the caller."""
    problems = model_mismatches(header, vehicle=vehicle, input_kind=input_kind, dt=dt,
                                control_dt=control_dt, kind=kind)
    if problems:
        raise ValueError(f"{source} does not fit the caller: {'; '.join(problems)}")


def load_model(path: str | os.PathLike, vehicle=None, dt: float | None = None,
               input_kind: str | None = None, kind: str | None = None, *,
               control_dt: float | None = None):
    """Load a model file; refuse (ValueError naming the field) when it does not fit the caller.

    Args:
        vehicle: a :class:`~almpc.systems.vehicles.Vehicle` or its name, or None (any).
        dt: the caller's model step [s], or None. input_kind: "thrust" | "pwm" | None.
        kind: "discrete" | "continuous" | None. control_dt: the caller's control period [s]
            (the model step must be a whole multiple), or None.

    Returns:
        :class:`DiscreteTimeMLP` or :class:`ContinuousTimeMLP`.
    """
    header, arrays = read_model_file(path)
    source = f"model file {path}"
    check_fits(header, source, vehicle=vehicle, dt=dt, input_kind=input_kind, kind=kind,
               control_dt=control_dt)
    return model_from_contents(header, arrays, source)


def read_header(path: str | os.PathLike) -> dict:
    """The JSON header of a model file (provenance, metrics, architecture)."""
    return read_model_file(path)[0]


def restamp_model_file(path: str | os.PathLike, out: str | os.PathLike | None = None) -> Path:
    """Rewrite a schema-1 model file as schema :data:`SCHEMA_VERSION` (digest over header and arrays).

    The old file's arrays are checked against its ``arrays_sha256`` first and written back bitwise
    unchanged; the header changes only in ``schema_version`` and ``provenance.restamped``.
    ``out`` defaults to ``path`` (replaced atomically).
    """
    path = Path(path)
    source = f"model file {path}"
    contents = _read_members(path)
    try:
        header = json.loads(contents.pop("header").tobytes().decode())
    except (KeyError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{source}: no readable header ({_one_line(err)})") from err
    if header.get("format") != FORMAT or header.get("schema_version") != 1:
        raise ValueError(f"{source}: schema_version {header.get('schema_version')!r} of format "
                         f"{header.get('format')!r}, expected a schema-1 {FORMAT!r} file to re-stamp")
    if arrays_digest(contents) != header.get("arrays_sha256"):
        raise ValueError(f"{source}: corrupted (arrays do not match arrays_sha256); not re-stamped")
    header["schema_version"] = SCHEMA_VERSION
    header.setdefault("provenance", {})["restamped"] = {
        "from_schema_version": 1, "reason": "file digest now covers the header as well as the arrays",
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}
    _check_header(source, header)
    _check_array_set(source, header, contents)
    _check_finite(contents, source)
    return _write_model_file(Path(out) if out is not None else path, header, contents)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split())[:200]


def _json_default(obj):
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return str(obj)


if __name__ == "__main__":  # python -m almpc.models.files restamp FILE...
    import sys

    if len(sys.argv) < 3 or sys.argv[1] != "restamp":
        sys.exit("usage: python -m almpc.models.files restamp FILE.npz [FILE.npz ...]")
    for name in sys.argv[2:]:
        print(f"re-stamped {restamp_model_file(name)}")
