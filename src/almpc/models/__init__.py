"""Learned dynamics: the discrete-time MLP, the continuous-time baseline, model files, export.

* :class:`DiscreteTimeMLP` / :class:`ContinuousTimeMLP`: numpy references (``mlp``, ``continuous``);
* ``torch_mlp``: PyTorch twins for training; ``symbolic``: CasADi views for the MPC;
* ``files``: ``save_model`` / ``load_model``; ``onnx_export``: ``export_onnx``;
* ``ensemble``: ``merge_discrete`` (K discrete models as one network predicting their mean);
* ``residual_physics``, ``lstm``, ``history_mlp``: prediction baselines and candidates (not flown);
* :func:`shipped_model`: the default models in ``almpc/assets/models/``.
"""

from __future__ import annotations

from pathlib import Path

from .continuous import ContinuousTimeMLP
from .mlp import DiscreteTimeMLP

__all__ = ["ContinuousTimeMLP", "DiscreteTimeMLP", "SHIPPED_DIR", "shipped_model", "shipped_model_path"]

SHIPPED_DIR = Path(__file__).resolve().parent.parent / "assets" / "models"


def shipped_model_path(vehicle_name: str, kind: str = "discrete") -> Path:
    """``almpc/assets/models/<vehicle>_<kind>.npz`` (whether or not it exists)."""
    if kind not in ("discrete", "continuous"):
        raise ValueError(f"kind: expected 'discrete' or 'continuous', got {kind!r}")
    return SHIPPED_DIR / f"{vehicle_name}_{kind}.npz"


def shipped_model(vehicle_name: str, kind: str = "discrete"):
    """The model shipped with almpc for ``vehicle_name`` ("paper250", "crazyflie").

    Raises FileNotFoundError (listing what is shipped and how to train one) when missing.
    """
    from .files import load_model

    path = shipped_model_path(vehicle_name, kind)
    if not path.is_file():
        available = sorted(p.stem for p in SHIPPED_DIR.glob("*.npz")) if SHIPPED_DIR.is_dir() else []
        raise FileNotFoundError(
            f"shipped model: none for vehicle {vehicle_name!r}, kind {kind!r} (expected {path}); "
            f"shipped: {available or 'none'}; train one with `almpc train` (see docs/models.md)")
    return load_model(path, vehicle=vehicle_name, kind=kind)
