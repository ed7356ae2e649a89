"""LSTM over a short history of states and inputs (a baseline of the field, e.g. NanoBench Task 1 "LSTM").

Numpy reference; the torch twin (:class:`almpc.models.torch_lstm.TorchLSTMDynamics`) computes the same
formula and agrees with it to 1e-10 in float64 (tested). One LSTM cell (PyTorch's gate order
``i, f, g, o``) reads ``z_k = [v, q (w >= 0), w, u]_k`` (14, normalised like the MLP's input) and a
linear head maps its hidden state to the residual of the next ``[v, q, w]``:

    (h_k, c_k) = LSTM(z_n,k, (h_{k-1}, c_{k-1}))         h, c: (H,), zero before the history
    o_k        = (W_out h_k + b_out) * output_std + output_mean                   (10)
    [v, q_raw, w]_{k+1} = [v, q (w >= 0), w]_k + o_k,   q = q_raw / ||q_raw||,   p_{k+1} = p_k + dt v_k

Prediction from a start ``k`` (:meth:`LSTMDynamics.predict`): the cell first reads the ``history``
logged pairs ``(x_j, u_j)``, ``j = k - L .. k - 1`` (warm-up, outputs unused), then rolls open loop
from the logged ``x_k``: each step feeds the state it predicted (and the logged input) back in. The
training loss is this rollout over ``horizon`` steps (:func:`almpc.learning.offline.train`, kind
"lstm"), i.e. the benchmark's multi-step training.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from almpc.systems.state import NU, NX

from .input_map import validate_model_input_map
from .mlp import INPUT_KINDS, NY, NZ, network_input, next_state_from_output


def sigmoid(a):
    return 0.5 * (1.0 + np.tanh(0.5 * a))  # = 1 / (1 + exp(-a)) without overflow


@dataclasses.dataclass(frozen=True, eq=False)
class LSTMDynamics:
    """Weights and normalisation of the LSTM baseline, with a numpy forward pass.

    Attributes:
        W_ih (4H, 14), W_hh (4H, H), b_ih, b_hh (4H,): the cell (gate order i, f, g, o).
        W_out (10, H), b_out (10,): the head.
        input_mean, input_std (14,), output_mean, output_std (10,): normalisation.
        history: logged steps the cell reads before a prediction starts (>= 1).
        dt: model step [s]. input_kind: "thrust" or "pwm". vehicle: the vehicle trained on.
    """

    W_ih: np.ndarray
    W_hh: np.ndarray
    b_ih: np.ndarray
    b_hh: np.ndarray
    W_out: np.ndarray
    b_out: np.ndarray
    input_mean: np.ndarray
    input_std: np.ndarray
    output_mean: np.ndarray
    output_std: np.ndarray
    dt: float
    history: int = 10
    input_kind: str = "thrust"
    vehicle: str = ""
    input_map: object = None  # see DiscreteTimeMLP.input_map

    def __post_init__(self):
        validate_model_input_map(self)
        names = ("W_ih", "W_hh", "b_ih", "b_hh", "W_out", "b_out", "input_mean", "input_std", "output_mean",
                 "output_std")
        for name in names:
            object.__setattr__(self, name, np.array(getattr(self, name), dtype=float))
        H = self.W_hh.shape[1] if self.W_hh.ndim == 2 else -1
        shapes = {"W_ih": (4 * H, NZ), "W_hh": (4 * H, H), "b_ih": (4 * H,), "b_hh": (4 * H,),
                  "W_out": (NY, H), "b_out": (NY,), "input_mean": (NZ,), "input_std": (NZ,),
                  "output_mean": (NY,), "output_std": (NY,)}
        for name, shape in shapes.items():
            if H < 1 or getattr(self, name).shape != shape:
                raise ValueError(f"{name}: expected shape {shape} (hidden size {H}), "
                                 f"got {getattr(self, name).shape}")
        for name in ("input_std", "output_std"):
            if not np.all(getattr(self, name) > 0):
                raise ValueError(f"{name}: expected all > 0, got {getattr(self, name)}")
        if int(self.history) != self.history or self.history < 1:
            raise ValueError(f"history: expected an integer >= 1 logged steps, got {self.history}")
        object.__setattr__(self, "history", int(self.history))
        if not self.dt > 0:
            raise ValueError(f"dt: expected > 0 s, got {self.dt}")
        if self.input_kind not in INPUT_KINDS:
            raise ValueError(f"input_kind: expected one of {INPUT_KINDS}, got {self.input_kind!r}")

    @property
    def hidden_size(self) -> int:
        return int(self.W_hh.shape[1])

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        return (self.hidden_size,)

    # --- forward pass -------------------------------------------------------------------------
    def zero_state(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros((n, self.hidden_size)), np.zeros((n, self.hidden_size))

    def cell(self, x, u, state):
        """One cell update from ``x (n, 13)``, ``u (n, 4)`` and ``(h, c)`` -> the new ``(h, c)``."""
        h, c = state
        z_n = (network_input(x, u) - self.input_mean) / self.input_std
        gates = z_n @ self.W_ih.T + self.b_ih + h @ self.W_hh.T + self.b_hh
        i, f, g, o = np.split(gates, 4, axis=-1)
        c = sigmoid(f) * c + sigmoid(i) * np.tanh(g)
        return sigmoid(o) * np.tanh(c), c

    def next_state(self, x, h) -> np.ndarray:
        """The next state ``(n, 13)`` of ``x (n, 13)`` from the cell's hidden state ``h (n, H)``."""
        o = (h @ self.W_out.T + self.b_out) * self.output_std + self.output_mean
        return next_state_from_output(x, o, True, "normalised", self.dt, "euler")

    def predict(self, X_hist, U_hist, x0, U) -> np.ndarray:
        """Open-loop prediction ``(n, T+1, 13)`` (``x0`` first) after reading the history.

        Args:
            X_hist (n, L, 13), U_hist (n, L, 4): the logged steps before the start (L may be 0).
            x0 (n, 13): the logged state at the start. U (n, T, 4): the inputs from the start on.
        """
        X_hist, U_hist = np.asarray(X_hist, float), np.asarray(U_hist, float)
        x, U = np.asarray(x0, float), np.asarray(U, float)
        state = self.zero_state(x.shape[0])
        for j in range(X_hist.shape[1]):
            state = self.cell(X_hist[:, j], U_hist[:, j], state)
        out = [x]
        for k in range(U.shape[1]):
            state = self.cell(x, U[:, k], state)
            x = self.next_state(x, state[0])
            out.append(x)
        return np.stack(out, axis=1)

    def rollout_windows(self, x, u, starts, n_steps: int, step_every: int = 1) -> np.ndarray:
        """Predictions ``(n, n_steps+1, 13)`` from rows ``starts`` of a flight's ``x (T, 13)``, ``u (T, 4)``.

        The history is the ``history`` rows before each start, every ``step_every`` rows (rows before
        the first are the first row repeated: a window at the very start sees a still history).
        Inputs from the start on are ``u[starts + k * step_every]``; ``x``/``u`` must cover them.
        """
        return self.predict(*logged_windows(x, u, starts, n_steps, step_every, self.history))


def logged_windows(x, u, starts, n_steps: int, step_every: int, history: int):
    """What a history model predicts from, for windows starting at rows ``starts (n,)`` of a flight's
    ``x (T, 13)``, ``u (T, 4)``: ``X_hist (n, L, 13)``, ``U_hist (n, L, 4)`` (the ``L = history`` rows
    before each start, every ``step_every`` rows; rows before the first are the first row repeated),
    ``x0 (n, 13)`` and the inputs ``U (n, n_steps, 4)`` = ``u[starts + k * step_every]``."""
    x, u = np.asarray(x, float), np.asarray(u, float)
    if x.ndim != 2 or x.shape[1] != NX or u.shape != (x.shape[0], NU):
        raise ValueError(f"rollout_windows: expected x (T, {NX}) and u (T, {NU}), got {x.shape}, {u.shape}")
    starts = np.asarray(starts, int)
    back = np.maximum(starts[:, None] + step_every * np.arange(-history, 0)[None, :], 0)
    ahead = starts[:, None] + step_every * np.arange(n_steps)[None, :]
    return x[back], u[back], x[starts], u[ahead]
