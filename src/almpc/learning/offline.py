"""Offline training of the discrete-time model and of the continuous-time baseline (PyTorch).

Paper, Sec. V: Adam, batch 1024, learning rate 1e-3 (its 20,000 epochs are the full setting;
the default here is a budget that trains a useful model in minutes on 2 cores, with early
stopping on the validation loss).

Discrete model: transitions ``(x_t, u_t, x_{t+1})`` at the model step; the loss is the
(optionally per-output weighted) MSE of the normalised outputs, plus, with ``rollout_steps =
k >= 2``, ``rollout_weight`` times the MSE of a k-step open-loop rollout of ``[v, q, w]``
scaled by the data's state std (the quaternion target's sign aligned with the prediction).

Continuous baseline: the same network and budget, regressing ``[v_dot, w_dot]`` labels from
Butterworth-filtered, central-differenced velocities (:func:`datasets.acceleration_labels`).

Determinism: ``torch.manual_seed(seed)``, ``torch.use_deterministic_algorithms(True)`` and a
seeded ``torch.Generator`` for the shuffles: on CPU the same seed gives the same weights, and
a run resumed from a checkpoint gives the same weights as an uninterrupted one.

Guard rails: a non-finite training or validation loss stops the run
(:class:`NonFiniteLossError`, naming the epoch and batch; no model is returned). A checkpoint
carries the training config, the SHA-256 of the training and validation arrays
(:func:`data_digest`), the vehicle, input kind and step; resuming refuses a checkpoint that
differs in any of them, naming each. A finished run removes its checkpoint (unless
``keep_checkpoint``).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from almpc.data.flightlog import FlightLog
from almpc.io import atomic_path
from almpc.models import heading
from almpc.models.heading import FRAMES
from almpc.models.mlp import NY, NZ, QUATERNION_OUTPUTS, network_input
from almpc.models.residual_physics import ResidualPhysicsMLP, residual_targets
from almpc.models.torch_mlp import TorchContinuousMLP, TorchDiscreteMLP
from almpc.systems.state import Q
from almpc.systems.vehicles import get_vehicle

from . import datasets

KINDS = ("discrete", "continuous", "residual_physics", "lstm", "history_mlp")
HISTORY_KINDS = ("lstm", "history_mlp")  # read logged steps before each prediction; trained on windows
LOSSES = ("mse", "huber", "cauchy")
_DTYPES = {"float32": torch.float32, "float64": torch.float64}
_EVAL_CHUNK = 65536


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of one training run (validated at construction).

    Attributes:
        kind: "discrete" (the paper's model) or "continuous" (the PI-MLP baseline).
        hidden_sizes: hidden layer widths (ELU after each).
        residual: discrete model predicts the increment of ``[v, q, w]`` (True) or the next value.
        epochs: maximum passes over the training data. batch_size, learning_rate: Adam's.
        rollout_steps: 0 or 1: one-step loss only; k >= 2 adds a k-step rollout loss (discrete).
        rollout_weight: weight of the rollout loss.
        output_weights: per-output weights of the one-step MSE (10 or 6 values), None = ones.
        patience: stop after this many epochs without a relative improvement of ``min_delta``
            in the validation loss (0: never stop early). The best weights are kept.
        checkpoint_every: epochs between checkpoints (when a checkpoint path is given).
        seed: torch seed (initialisation and shuffles). dtype: "float32" or "float64".
        acc_cutoff_hz, acc_filter_order: low-pass of the continuous baseline's labels.
        weight_decay: Adam's L2 term (0 as in the paper).
        loss: per-element penalty of the one-step error in normalised output units (see
            :func:`robust_penalty`): "mse" (the paper's), "huber" or "cauchy" (robust to outlier
            labels, e.g. motion-capture glitches). The rollout loss stays a mean square.
        loss_scale: the robust losses' scale ``c`` in normalised units (> 0): errors below ``c``
            are penalised like the MSE, larger ones linearly (huber) or logarithmically (cauchy).
        frame: discrete model's input frame, "world" (the paper's) or "heading" (each transition
            expressed in the heading frame of its first state: a yaw-equivariant model, see
            :mod:`almpc.models.heading`).
        history: kinds "lstm" (logged steps the cell reads before each prediction; its
            ``rollout_steps`` is the horizon of the rollout loss, the only loss of that kind) and
            "history_mlp" (past steps of body rate and input it reads; one-step loss unless
            ``rollout_steps >= 2``).
        window_stride: kinds "lstm", "history_mlp" and "discrete" with a rollout loss
            (``rollout_steps >= 2``): keep every n-th training window (a budget knob; 1 = all).
        quaternion_output: kind "discrete" only: "normalised" (default) or "raw" (the paper's non-unit
            output, :class:`~almpc.models.mlp.DiscreteTimeMLP`); the one-step loss is the same for
            both (it compares the network's outputs), the rollout loss rolls the chosen form.

    Kinds "residual_physics" (:mod:`almpc.models.residual_physics`: the MLP learns the one-step
    residual of the nominal physics model; one-step loss only) and "lstm"
    (:mod:`almpc.models.lstm`) are baselines of the field; their ``hidden_sizes`` is one width for "lstm".
    Kind "history_mlp" (:mod:`almpc.models.history_mlp`, world frame, MSE) is the discrete model
    with a short history of body rates and inputs (prediction-only).
    """

    kind: str = "discrete"
    hidden_sizes: tuple[int, ...] = (64, 32, 32)
    residual: bool = True
    epochs: int = 300
    batch_size: int = 1024
    learning_rate: float = 1e-3
    rollout_steps: int = 0
    rollout_weight: float = 1.0
    output_weights: tuple[float, ...] | None = None
    patience: int = 30
    min_delta: float = 1e-3
    checkpoint_every: int = 10
    seed: int = 0
    dtype: str = "float32"
    acc_cutoff_hz: float = 15.0
    acc_filter_order: int = 4
    weight_decay: float = 0.0
    loss: str = "mse"
    loss_scale: float = 1.0
    frame: str = "world"
    history: int = 10
    window_stride: int = 1
    quaternion_output: str = "normalised"

    def __post_init__(self):
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        if self.output_weights is not None:
            object.__setattr__(self, "output_weights", tuple(float(w) for w in self.output_weights))
        checks = [
            ("kind", self.kind in KINDS, f"one of {KINDS}", self.kind),
            ("hidden_sizes", bool(self.hidden_sizes) and min(self.hidden_sizes) >= 1,
             "one or more positive widths", self.hidden_sizes),
            ("epochs", self.epochs >= 1, ">= 1", self.epochs),
            ("batch_size", self.batch_size >= 1, ">= 1", self.batch_size),
            ("learning_rate", self.learning_rate > 0, "> 0", self.learning_rate),
            ("rollout_steps", self.rollout_steps >= 0, ">= 0", self.rollout_steps),
            ("rollout_steps", self.kind in ("discrete", *HISTORY_KINDS) or self.rollout_steps <= 1,
             "0 or 1 for the continuous baseline (trained on accelerations) and the residual physics "
             "model (one-step loss)", self.rollout_steps),
            ("rollout_steps", self.kind != "lstm" or self.rollout_steps >= 1,
             ">= 1 for the lstm (the horizon of its rollout loss)", self.rollout_steps),
            ("hidden_sizes", self.kind != "lstm" or len(self.hidden_sizes) == 1,
             "one width (the LSTM's hidden size) for the lstm", self.hidden_sizes),
            ("history", self.history >= 1, ">= 1 logged steps", self.history),
            ("window_stride", self.window_stride >= 1, ">= 1", self.window_stride),
            ("window_stride", self.window_stride == 1 or self.kind in HISTORY_KINDS
             or (self.kind == "discrete" and self.rollout_steps >= 2),
             "1 unless the kind is lstm, history_mlp or discrete with a rollout loss (rollout_steps >= 2)",
             self.window_stride),
            ("quaternion_output", self.quaternion_output in QUATERNION_OUTPUTS,
             f"one of {QUATERNION_OUTPUTS}", self.quaternion_output),
            ("quaternion_output", self.kind == "discrete" or self.quaternion_output == "normalised",
             "'normalised' for the kinds other than discrete", self.quaternion_output),
            ("rollout_weight", self.rollout_weight >= 0, ">= 0", self.rollout_weight),
            ("patience", self.patience >= 0, ">= 0 (0 disables early stopping)", self.patience),
            ("min_delta", self.min_delta >= 0, ">= 0", self.min_delta),
            ("checkpoint_every", self.checkpoint_every >= 1, ">= 1", self.checkpoint_every),
            ("dtype", self.dtype in _DTYPES, f"one of {tuple(_DTYPES)}", self.dtype),
            ("acc_cutoff_hz", self.acc_cutoff_hz > 0, "> 0 Hz", self.acc_cutoff_hz),
            ("acc_filter_order", self.acc_filter_order >= 1, ">= 1", self.acc_filter_order),
            ("weight_decay", self.weight_decay >= 0, ">= 0", self.weight_decay),
            ("loss", self.loss in LOSSES, f"one of {LOSSES}", self.loss),
            ("loss_scale", math.isfinite(self.loss_scale) and self.loss_scale > 0,
             "a finite scale > 0 (normalised output units)", self.loss_scale),
            ("frame", self.frame in FRAMES, f"one of {FRAMES}", self.frame),
            ("frame", self.kind == "discrete" or self.frame == "world",
             "'world' for the kinds other than discrete", self.frame),
            ("loss", self.kind not in HISTORY_KINDS or self.loss == "mse",
             "'mse' for the history models (lstm, history_mlp)", self.loss),
        ]
        n_out = 6 if self.kind == "continuous" else NY
        if self.output_weights is not None:
            checks.append(("output_weights", len(self.output_weights) == n_out
                           and min(self.output_weights) >= 0, f"{n_out} values >= 0", self.output_weights))
        for name, ok, expected, got in checks:
            if not ok:
                raise ValueError(f"TrainConfig.{name}: expected {expected}, got {got!r}")

    @property
    def window_steps(self) -> int:
        return max(1, self.rollout_steps)


@dataclasses.dataclass(eq=False)
class TrainResult:
    """Outcome of :func:`train`: the best model (numpy reference), its history and metrics.

    ``data_sha256``: :func:`data_digest` of the training and validation arrays.
    """

    model: object
    history: list[dict]
    metrics: dict
    config: TrainConfig
    data_sha256: str = ""


class NonFiniteLossError(RuntimeError):
    """Training stopped: a loss became NaN or infinite (the message names the epoch and batch)."""


# --- data -------------------------------------------------------------------------------------
@dataclasses.dataclass(eq=False)
class _Tensors:
    z: torch.Tensor  # (M, 14) network inputs (un-normalised)
    y: torch.Tensor  # (M, n_out) normalised targets
    X: torch.Tensor | None = None  # (M, k+1, 13) windows, for the rollout loss
    U: torch.Tensor | None = None  # (M, k, 4)

    def __len__(self) -> int:
        return self.z.shape[0]


def _discrete_arrays(flights, dt: float, config: TrainConfig):
    X, U = datasets.transition_windows(flights, dt, config.window_steps)
    X, U = X[::config.window_stride], U[::config.window_stride]  # stride > 1 only with a rollout loss
    X0, X1 = X[:, 0], X[:, 1]
    if config.frame == "heading":  # both states in the heading frame of the first (the rollout
        X0, cs = heading.to_heading_frame(X0)  # windows X stay in the world frame: the torch
        X1 = heading.to_heading_frame(X1, cs)[0]  # step changes frames itself)
    z = network_input(X0, U[:, 0])
    o = datasets.discrete_targets(X0, X1, config.residual)
    return z, o, X, U


def _rollout_state_scale(arrays, norm: datasets.Normalization, frame: str) -> np.ndarray:
    """Per-component scale ``(10,)`` of the rollout loss on the world-frame ``[v, q, w]``: their std.

    For a world-frame model that is its input std; a heading-frame model's inputs differ (its
    quaternion's ``z`` is identically 0), so the world-frame states' std is taken from the windows.
    """
    _, _, X, U = arrays
    if X is None or frame == "world":
        return norm.input_std[:10]
    return np.maximum(network_input(X[:, 0], U[:, 0])[:, :10].std(0), datasets.INPUT_STD_FLOOR)


def _residual_physics_arrays(flights, dt: float, config: TrainConfig, vehicle, input_kind: str):
    """As the discrete model's, the targets being the logged next ``[v, q, w]`` minus the physics model's."""
    X, U = datasets.transition_windows(flights, dt, 1)
    z = network_input(X[:, 0], U[:, 0])
    o = residual_targets(X[:, 0], U[:, 0], X[:, 1], dt, vehicle, input_kind)
    return z, o, X, U


def _arrays(flights, dt: float, config: TrainConfig, vehicle=None, input_kind: str = "thrust"):
    if config.kind == "discrete":
        return _discrete_arrays(flights, dt, config)
    if config.kind == "residual_physics":
        return _residual_physics_arrays(flights, dt, config, vehicle, input_kind)
    z, acc = datasets.acceleration_samples(flights, config.acc_cutoff_hz, config.acc_filter_order)
    return z, acc, None, None


def _tensors(arrays, norm: datasets.Normalization, dtype, keep_windows: bool) -> _Tensors:
    z, o, X, U = arrays
    y = (o - norm.output_mean) / norm.output_std

    def t(a):
        return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)

    return _Tensors(t(z), t(y), t(X) if keep_windows else None, t(U) if keep_windows else None)


def _new_net(config: TrainConfig, dt: float, vehicle: str, input_kind: str, norm):
    dtype = _DTYPES[config.dtype]
    if config.kind in ("discrete", "residual_physics"):  # the residual model's network is this one's
        net = TorchDiscreteMLP(config.hidden_sizes, dt=dt, residual=config.residual,
                               input_kind=input_kind, vehicle=vehicle, frame=config.frame,
                               quaternion_output=config.quaternion_output, dtype=dtype)
    else:
        net = TorchContinuousMLP(config.hidden_sizes, dt=dt, input_kind=input_kind, vehicle=vehicle,
                                 dtype=dtype)
    net.set_normalization(norm.input_mean, norm.input_std, norm.output_mean, norm.output_std)
    return net


# --- losses -----------------------------------------------------------------------------------
def robust_penalty(err: torch.Tensor, loss: str, scale: float) -> torch.Tensor:
    """Element-wise penalty ``rho(e)`` of normalised errors ``err`` (any shape), ``rho(e) ~ e^2`` near 0.

    * ``"mse"``: ``e^2``;
    * ``"huber"``: ``e^2`` for ``|e| <= c``, else ``2 c |e| - c^2`` (twice torch's Huber with
      ``delta = c``, so that small errors cost exactly what they cost under the MSE);
    * ``"cauchy"``: ``c^2 log(1 + e^2 / c^2)`` (the Lorentzian: an outlier's gradient decays as 1/e).

    ``scale`` is ``c`` in normalised output units (the outputs have unit std in the training data).
    """
    if loss == "mse":
        return err * err
    if loss == "huber":
        a = err.abs()
        return torch.where(a <= scale, err * err, 2.0 * scale * a - scale * scale)
    if loss == "cauchy":
        return scale * scale * torch.log1p((err / scale) ** 2)
    raise ValueError(f"loss: expected one of {LOSSES}, got {loss!r}")


def _one_step_loss(net, z, y, weights, loss: str = "mse", scale: float = 1.0) -> torch.Tensor:
    err = net.normalized_output(net.normalize_input(z)) - y
    if loss == "mse":  # the original expression, kept verbatim: default runs stay bit-identical
        return torch.mean(err * err * weights)
    return torch.mean(robust_penalty(err, loss, scale) * weights)


def _rollout_loss(net: TorchDiscreteMLP, X, U, state_scale) -> torch.Tensor:
    """MSE of ``[v, q, w]`` over a k-step open-loop rollout, scaled by ``state_scale (10,)``."""
    x = X[:, 0]
    total = 0.0
    steps = U.shape[1]
    for j in range(steps):
        x = net.step(x, U[:, j])
        target = X[:, j + 1]
        q_true = target[:, Q]
        sign = torch.where((q_true * x[:, Q].detach()).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(x.dtype)
        err = torch.cat([x[:, 3:6] - target[:, 3:6], x[:, Q] - sign * q_true, x[:, 10:13] - target[:, 10:13]],
                        dim=-1) / state_scale
        total = total + torch.mean(err * err)
    return total / steps


def _finite_loss(loss: torch.Tensor, epoch: int, batch: str) -> float:
    """The batch's loss as a float, checked before the optimiser's step (so the weights stay those of
    the last batch): a NonFiniteLossError naming ``epoch`` and ``batch`` (e.g. "3 of 12") if not finite."""
    value = float(loss.detach())
    if not math.isfinite(value):
        raise NonFiniteLossError(f"training: loss {value} at epoch {epoch} (batch {batch}); stopped, no "
                                 f"model written (expected a finite loss: lower the learning rate or check "
                                 f"the data)")
    return value


def _batch_loss(net, data: _Tensors, idx, weights, config, state_scale) -> torch.Tensor:
    loss = _one_step_loss(net, data.z[idx], data.y[idx], weights, config.loss, config.loss_scale)
    if config.rollout_steps >= 2 and config.rollout_weight > 0:
        loss = loss + config.rollout_weight * _rollout_loss(net, data.X[idx], data.U[idx], state_scale)
    return loss


def _evaluate(net, data: _Tensors, weights, config, state_scale) -> float:
    with torch.no_grad():
        total = 0.0
        for start in range(0, len(data), _EVAL_CHUNK):
            idx = torch.arange(start, min(start + _EVAL_CHUNK, len(data)))
            total += float(_batch_loss(net, data, idx, weights, config, state_scale)) * idx.numel()
        return total / len(data)


def data_digest(train_arrays, val_arrays) -> str:
    """SHA-256 of the training arrays ``(z, targets, X, U)`` and of the validation ones (or None):
    the same flights, split, step and model kind give the same digest."""
    h = hashlib.sha256()
    for part, arrays in (("train", train_arrays), ("val", val_arrays)):
        h.update(f"|{part}".encode())
        for a in arrays or ():
            if a is None:
                h.update(b"|none")
                continue
            a = np.ascontiguousarray(a, dtype=np.float64)
            h.update(f"|{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


# --- checkpoints ------------------------------------------------------------------------------
def _atomic_torch_save(obj, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def _config_signature(config: TrainConfig) -> dict:
    """The fields a resumed run must share with the checkpoint (``epochs``/``patience`` may grow)."""
    d = dataclasses.asdict(config)
    for free in ("epochs", "patience", "checkpoint_every"):
        d.pop(free)
    if d["loss"] == "mse":  # checkpoints written before the loss option existed still resume
        d.pop("loss")
        d.pop("loss_scale")
    if d["frame"] == "world":  # the same for the frame option
        d.pop("frame")
    if d["kind"] not in HISTORY_KINDS:  # fields of those only: the other kinds' checkpoints still resume
        d.pop("history")
        if d["window_stride"] == 1:  # (a discrete rollout loss may stride its windows)
            d.pop("window_stride")
    if d["quaternion_output"] == "normalised":
        d.pop("quaternion_output")
    d["hidden_sizes"] = list(d["hidden_sizes"])
    if d["output_weights"] is not None:
        d["output_weights"] = list(d["output_weights"])
    return d


# --- training ---------------------------------------------------------------------------------
def set_determinism(seed: int) -> torch.Generator:
    """Seed torch, force deterministic kernels; returns the generator for the shuffles."""
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)
    return torch.Generator().manual_seed(seed)


def train(train_flights: list[FlightLog], val_flights: list[FlightLog], config: TrainConfig, *,
          dt: float, vehicle: str, input_kind: str = "thrust", checkpoint_path=None, resume: bool = False,
          progress: bool = False, log=None, keep_checkpoint: bool = False) -> TrainResult:
    """Train one model; returns the best (lowest validation loss) weights as a numpy model.

    Args:
        train_flights, val_flights: whole flights (``val_flights`` may be empty: no early stop).
        dt: model step [s] (an integer multiple of the flights' sample period).
        vehicle, input_kind: recorded in the model.
        checkpoint_path: ``<out>.ckpt``; written every ``config.checkpoint_every`` epochs.
        resume: continue from ``checkpoint_path`` (its config, data digest, vehicle, input kind and
            step must match; epochs/patience may differ).
        progress: show a tqdm progress bar on stderr. log: optional ``callable(str)``.
        keep_checkpoint: keep the checkpoint of the finished run (the CLI removes it itself once
            the model file is written); by default a finished run removes it.

    Raises:
        NonFiniteLossError: a training or validation loss became NaN/inf (nothing is returned).
    """
    if not train_flights:
        raise ValueError("train_flights: expected at least one flight")
    if config.kind in HISTORY_KINDS:
        if resume:
            raise ValueError(f"resume: kind {config.kind!r} writes no checkpoints; expected a fresh run")
        return train_history_model(train_flights, val_flights, config, dt=dt, vehicle=vehicle,
                                   input_kind=input_kind, progress=progress, log=log)
    generator = set_determinism(config.seed)
    dtype = _DTYPES[config.dtype]
    physics_vehicle = get_vehicle(vehicle) if config.kind == "residual_physics" else None
    train_arrays = _arrays(train_flights, dt, config, physics_vehicle, input_kind)
    norm = datasets.normalization(train_arrays[0], train_arrays[1])
    keep_windows = config.rollout_steps >= 2
    data = _tensors(train_arrays, norm, dtype, keep_windows)
    val_arrays = _arrays(val_flights, dt, config, physics_vehicle, input_kind) if val_flights else None
    val = _tensors(val_arrays, norm, dtype, keep_windows) if val_flights else None
    identity = {"data_sha256": data_digest(train_arrays, val_arrays), "vehicle": vehicle,
                "input_kind": input_kind, "dt": float(dt)}
    net = _new_net(config, dt, vehicle, input_kind, norm)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    n_out = data.y.shape[1]
    weights = torch.as_tensor(config.output_weights or [1.0] * n_out, dtype=dtype)
    state_scale = torch.as_tensor(_rollout_state_scale(train_arrays, norm, config.frame), dtype=dtype)
    state = {"epoch": 0, "best_val": math.inf, "best_epoch": 0, "bad_epochs": 0, "history": [],
             "best_state": copy.deepcopy(net.state_dict()), "train_time_s": 0.0}
    checkpoint_path = Path(checkpoint_path) if checkpoint_path else None
    if resume:
        state = _resume(checkpoint_path, config, identity, net, optimizer, generator)

    bar = _progress_bar(config.epochs, state["epoch"], progress)
    stopped_early = False
    while state["epoch"] < config.epochs:
        t0 = time.perf_counter()
        train_loss = _train_epoch(net, optimizer, data, generator, weights, config, state_scale,
                                  epoch=state["epoch"] + 1)
        state["train_time_s"] += time.perf_counter() - t0
        val_loss = _evaluate(net, val, weights, config, state_scale) if val is not None else train_loss
        if not math.isfinite(val_loss):
            raise NonFiniteLossError(f"training: validation loss {val_loss} at epoch {state['epoch'] + 1}; "
                                     f"stopped, no model written (expected a finite loss: lower the "
                                     f"learning rate or check the data)")
        state["epoch"] += 1
        state["history"].append({"epoch": state["epoch"], "train_loss": train_loss, "val_loss": val_loss})
        if val_loss < state["best_val"] * (1.0 - config.min_delta):
            state.update(best_val=val_loss, best_epoch=state["epoch"], bad_epochs=0,
                         best_state=copy.deepcopy(net.state_dict()))
        else:
            state["bad_epochs"] += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(train=f"{train_loss:.3g}", val=f"{val_loss:.3g}", best=state["best_epoch"])
        if checkpoint_path and state["epoch"] % config.checkpoint_every == 0:
            _save_checkpoint(checkpoint_path, config, identity, net, optimizer, generator, state)
        if val is not None and config.patience and state["bad_epochs"] >= config.patience:
            stopped_early = True
            break
    if bar is not None:
        bar.close()
    if checkpoint_path and keep_checkpoint:
        _save_checkpoint(checkpoint_path, config, identity, net, optimizer, generator, state)
    elif checkpoint_path:
        checkpoint_path.unlink(missing_ok=True)  # finished: nothing left to resume
    if log and stopped_early:
        log(f"early stop at epoch {state['epoch']} (best {state['best_epoch']})")
    net.load_state_dict(state["best_state"])
    model = net.to_numpy_model()
    if config.kind == "residual_physics":
        model = ResidualPhysicsMLP(model.weights, model.biases, model.input_mean, model.input_std,
                                   model.output_mean, model.output_std, dt, input_kind=input_kind,
                                   vehicle=vehicle)
    metrics = _metrics(model, state, stopped_early, len(data), val_flights, dt, config)
    rows_kind = "continuous" if config.kind == "continuous" else "discrete"
    metrics["unused_train_data"] = datasets.unused_rows(train_flights, dt, config.window_steps,
                                                        kind=rows_kind, order=config.acc_filter_order)
    return TrainResult(model, state["history"], metrics, config, identity["data_sha256"])


def _train_epoch(net, optimizer, data: _Tensors, generator, weights, config, state_scale,
                 epoch: int = 0) -> float:
    net.train()
    perm = torch.randperm(len(data), generator=generator)
    total = 0.0
    n_batches = -(-len(data) // config.batch_size)
    for batch, start in enumerate(range(0, len(data), config.batch_size)):
        idx = perm[start:start + config.batch_size]
        optimizer.zero_grad(set_to_none=True)
        loss = _batch_loss(net, data, idx, weights, config, state_scale)
        value = _finite_loss(loss, epoch, f"{batch + 1} of {n_batches}")
        loss.backward()
        optimizer.step()
        total += value * idx.numel()
    net.eval()
    return total / len(data)


def _save_checkpoint(path, config, identity, net, optimizer, generator, state) -> None:
    _atomic_torch_save({"config": _config_signature(config), **identity, "model": net.state_dict(),
                        "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
                        "torch_rng": torch.get_rng_state(), **state}, path)


def _resume(path, config, identity, net, optimizer, generator) -> dict:
    if path is None or not path.is_file():
        raise FileNotFoundError(f"resume: no checkpoint at {path}")
    ckpt = torch.load(path, weights_only=True)
    diff = checkpoint_differences(ckpt, config, identity)
    if diff:
        raise ValueError(f"resume: checkpoint {path} belongs to another run ({'; '.join(diff)}); "
                         f"expected the same data, vehicle and settings (or start over without --resume)")
    net.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    generator.set_state(ckpt["generator"])
    torch.set_rng_state(ckpt["torch_rng"])
    return {k: ckpt[k] for k in ("epoch", "best_val", "best_epoch", "bad_epochs", "history", "best_state",
                                 "train_time_s")}


def checkpoint_differences(ckpt: dict, config: TrainConfig, identity: dict) -> list[str]:
    """What differs between a checkpoint and this run: ``"field: checkpoint A, this run B"`` strings."""
    out = []
    for key in ("data_sha256", "vehicle", "input_kind", "dt"):
        mine, theirs = identity[key], ckpt.get(key, "absent (a checkpoint of an older almpc)")
        if theirs != mine:
            if key == "data_sha256" and isinstance(theirs, str) and len(theirs) == 64:
                theirs, mine = theirs[:12] + "...", mine[:12] + "..."
            out.append(f"{key}: checkpoint {theirs!r}, this run {mine!r}")
    signature = _config_signature(config)
    theirs = ckpt.get("config", {})
    for key in sorted(set(theirs) | set(signature)):
        if theirs.get(key) != signature.get(key):
            out.append(f"config.{key}: checkpoint {theirs.get(key)!r}, this run {signature.get(key)!r}")
    return out


def _progress_bar(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="epoch", file=sys.stderr, dynamic_ncols=True)


def _metrics(model, state, stopped_early, n_train, val_flights, dt, config) -> dict:
    metrics = {
        "epochs_run": state["epoch"],
        "best_epoch": state["best_epoch"],
        "best_val_loss": state["best_val"],
        "final_train_loss": state["history"][-1]["train_loss"] if state["history"] else None,
        "stopped_early": stopped_early,
        "train_samples": n_train,
        "train_time_s": state["train_time_s"],
    }
    if val_flights:
        metrics["val_one_step"] = one_step_errors(model, val_flights, dt)
    return metrics


def one_step_errors(model, flights: list[FlightLog], dt: float) -> dict:
    """One-step RMSE of ``model.step`` at step ``dt`` over all transitions of ``flights``.

    Returns ``{"v_rmse": m/s, "w_rmse": rad/s, "attitude_rmse_deg": deg, "samples": M}``; ``v_rmse`` /
    ``w_rmse`` are component RMSEs (:mod:`almpc.learning.metrics`: RMS error norm / sqrt 3; model files
    trained before that definition was unified store the RMS error norm).
    """
    from almpc.geometry import quaternion as qt
    from almpc.learning.metrics import component_rmse

    X, U = datasets.transition_windows(flights, dt, 1)
    pred = model.step(X[:, 0], U[:, 0])
    true = X[:, 1]
    angle = np.linalg.norm(qt.boxminus(pred[:, Q], true[:, Q]), axis=-1)
    return {
        "v_rmse": component_rmse(pred[:, 3:6], true[:, 3:6]),
        "w_rmse": component_rmse(pred[:, 10:13], true[:, 10:13]),
        "attitude_rmse_deg": float(np.degrees(np.sqrt(np.mean(angle**2)))),
        "samples": int(X.shape[0]),
    }


# --- history models (the LSTM baseline, the history MLP): loss over windows after a history ------
def history_windows(flights: list[FlightLog], dt: float, config: TrainConfig):
    """``X (M, L+K+1, 13)``, ``U (M, L+K, 4)``: ``L = history`` logged steps, then the ``K`` predicted ones
    (``K = rollout_steps``, at least 1; every ``window_stride``-th window of
    :func:`datasets.transition_windows`)."""
    X, U = datasets.transition_windows(flights, dt, config.history + config.window_steps)
    return X[::config.window_stride], U[::config.window_stride]


def _lstm_loss(net, X, U, L: int, state_scale) -> torch.Tensor:
    """MSE of ``[v, q, w]`` (scaled by ``state_scale (10,)``) over the rollout after ``L`` history steps."""
    pred = net(X[:, :L], U[:, :L], X[:, L], U[:, L:])[:, 1:]
    target = X[:, L + 1:]
    q_true = target[..., Q]
    sign = torch.where((q_true * pred[..., Q].detach()).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(pred.dtype)
    err = torch.cat([pred[..., 3:6] - target[..., 3:6], pred[..., Q] - sign * q_true,
                     pred[..., 10:13] - target[..., 10:13]], dim=-1) / state_scale
    return torch.mean(err * err)


def _history_evaluate(net, X, U, L, state_scale) -> float:
    with torch.no_grad():
        total = 0.0
        chunk = max(1, _EVAL_CHUNK // 16)
        for start in range(0, X.shape[0], chunk):
            stop = min(start + chunk, X.shape[0])
            total += float(_lstm_loss(net, X[start:stop], U[start:stop], L, state_scale)) * (stop - start)
        return total / X.shape[0]


def train_history_model(train_flights: list[FlightLog], val_flights: list[FlightLog], config: TrainConfig, *,
                        dt: float, vehicle: str, input_kind: str = "thrust", progress: bool = False,
                        log=None) -> TrainResult:
    """Train a history model on the ``K``-step rollout loss after ``L = history`` logged steps: the LSTM
    baseline (:mod:`almpc.models.lstm`, ``K = rollout_steps``) or the history MLP
    (:mod:`almpc.models.history_mlp`, ``K = 1``: the one-step loss, unless ``rollout_steps >= 2``).

    Same optimiser, seeding, early stopping (best validation weights kept) and non-finite guard as
    :func:`train`; no checkpoints. Normalisation: the network inputs and one-step residual targets at
    the first predicted step of every window (the history MLP's past rates and inputs take the stats of
    the current ones). The loss divides each ``[v, q, w]`` error by the state's std (LSTM) or by the
    residual's std (history MLP: at ``K = 1`` the discrete model's one-step MSE in normalised output
    units). ``metrics["val_one_step"]``: one step after the history.
    """
    generator = set_determinism(config.seed)
    dtype = _DTYPES[config.dtype]
    L = config.history
    X, U = history_windows(train_flights, dt, config)
    norm = datasets.normalization(network_input(X[:, L], U[:, L]),
                                  datasets.discrete_targets(X[:, L], X[:, L + 1], True))
    val = history_windows(val_flights, dt, config) if val_flights else None
    data_sha = data_digest((X, U), val)
    net, state_scale = _history_net(config, norm, dt=dt, vehicle=vehicle, input_kind=input_kind, dtype=dtype)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    Xt, Ut = torch.as_tensor(X, dtype=dtype), torch.as_tensor(U, dtype=dtype)
    Xv, Uv = (torch.as_tensor(a, dtype=dtype) for a in val) if val is not None else (None, None)
    best = {"val": math.inf, "epoch": 0, "state": copy.deepcopy(net.state_dict())}
    history, bad, train_time, stopped_early = [], 0, 0.0, False
    bar = _progress_bar(config.epochs, 0, progress)
    for epoch in range(1, config.epochs + 1):
        t0 = time.perf_counter()
        perm = torch.randperm(Xt.shape[0], generator=generator)
        total = 0.0
        for batch, start in enumerate(range(0, Xt.shape[0], config.batch_size)):
            idx = perm[start:start + config.batch_size]
            optimizer.zero_grad(set_to_none=True)
            loss = _lstm_loss(net, Xt[idx], Ut[idx], L, state_scale)
            value = _finite_loss(loss, epoch, f"{batch + 1}")
            loss.backward()
            optimizer.step()
            total += value * idx.numel()
        train_time += time.perf_counter() - t0
        train_loss = total / Xt.shape[0]
        val_loss = _history_evaluate(net, Xv, Uv, L, state_scale) if Xv is not None else train_loss
        if not math.isfinite(val_loss):
            raise NonFiniteLossError(f"training: validation loss {val_loss} at epoch {epoch}; stopped, no "
                                     f"model written (expected a finite loss: lower the learning rate or "
                                     f"check the data)")
        history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss})
        if val_loss < best["val"] * (1.0 - config.min_delta):
            best.update(val=val_loss, epoch=epoch, state=copy.deepcopy(net.state_dict()))
            bad = 0
        else:
            bad += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(train=f"{train_loss:.3g}", val=f"{val_loss:.3g}", best=best["epoch"])
        if Xv is not None and config.patience and bad >= config.patience:
            stopped_early = True
            break
    if bar is not None:
        bar.close()
    if log and stopped_early:
        log(f"early stop at epoch {len(history)} (best {best['epoch']})")
    net.load_state_dict(best["state"])
    model = net.to_numpy_model()
    metrics = {"epochs_run": len(history), "best_epoch": best["epoch"], "best_val_loss": best["val"],
               "final_train_loss": history[-1]["train_loss"], "stopped_early": stopped_early,
               "train_samples": int(X.shape[0]), "train_time_s": train_time}
    if val is not None:
        metrics["val_one_step"] = history_one_step_errors(model, *val)
    metrics["unused_train_data"] = datasets.unused_rows(train_flights, dt, L + config.rollout_steps)
    return TrainResult(model, history, metrics, config, data_sha)


def _history_net(config: TrainConfig, norm, *, dt: float, vehicle: str, input_kind: str, dtype):
    """The torch net of a history kind with its normalisation set, and the loss's per-state scale (10,)."""
    from almpc.models.history_mlp import PER_STEP
    from almpc.models.torch_lstm import TorchLSTMDynamics
    from almpc.models.torch_mlp import TorchHistoryMLP

    L = config.history
    if config.kind == "lstm":
        net = TorchLSTMDynamics(config.hidden_sizes[0], dt=dt, history=L, input_kind=input_kind,
                                vehicle=vehicle, dtype=dtype)
        net.set_normalization(norm.input_mean, norm.input_std, norm.output_mean, norm.output_std)
        return net, torch.as_tensor(norm.input_std[:10], dtype=dtype)
    net = TorchHistoryMLP(config.hidden_sizes, dt=dt, history=L, input_kind=input_kind, vehicle=vehicle,
                          dtype=dtype)
    past = slice(NZ - PER_STEP, NZ)  # [w, u] of the current step: the stats of every past one
    net.set_normalization(np.concatenate([norm.input_mean, np.tile(norm.input_mean[past], L)]),
                          np.concatenate([norm.input_std, np.tile(norm.input_std[past], L)]),
                          norm.output_mean, norm.output_std)
    return net, torch.as_tensor(norm.output_std, dtype=dtype)


def history_one_step_errors(model, X, U) -> dict:
    """As :func:`one_step_errors` for a history model (LSTM, history MLP) on windows
    ``X (M, L+K+1, 13)``, ``U (M, L+K, 4)``: the step after the history."""
    from almpc.geometry import quaternion as qt
    from almpc.learning.metrics import component_rmse

    L = model.history
    pred = model.predict(X[:, :L], U[:, :L], X[:, L], U[:, L:L + 1])[:, 1]
    true = X[:, L + 1]
    angle = np.linalg.norm(qt.boxminus(pred[:, Q], true[:, Q]), axis=-1)
    return {"v_rmse": component_rmse(pred[:, 3:6], true[:, 3:6]),
            "w_rmse": component_rmse(pred[:, 10:13], true[:, 10:13]),
            "attitude_rmse_deg": float(np.degrees(np.sqrt(np.mean(angle**2)))), "samples": int(X.shape[0])}
