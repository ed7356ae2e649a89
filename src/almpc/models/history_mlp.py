"""A discrete-time MLP that also reads the last ``k`` body rates and inputs (issue 14: "a short input
history"; beyond the paper, prediction-only).

The paper's model is Markov in ``x = [p, v, q, w]``: ``x' = h(x, u)``. On the Crazyflie's logs the
angular rates are where it falls short, and the rate response lags the command (the identified input
delay is 0.04 s, the motors' lag on top). This model widens the input with a shift register of the
last ``k`` steps' body rates and inputs:

    z = [v, q (w >= 0), w, u,  w_{t-1}, u_{t-1}, ..., w_{t-k}, u_{t-k}]      (14 + 7k)

and is otherwise the residual discrete model (:mod:`almpc.models.mlp`: ELU layers, normalisation,
``[v, q, w]' = [v, q, w] + o``, unit quaternion, ``p' = p + dt v``), in the world frame. Body rates
and inputs do not depend on the heading, so the history needs no frame. Along a rollout the register
shifts in the model's own predicted rate and the logged input; before the start it holds the logged
rows (:meth:`HistoryMLP.rollout_windows`, as the LSTM baseline reads its history).

Not flyable: the MPC's state is the 13-vector, and it would have to carry the register
(``check_model_fits`` refuses the kind). Trained by :func:`almpc.learning.offline.train_history_model`
(``almpc train --kind history_mlp --history K``), on the one-step loss (``--rollout-steps`` > 1: a
rollout loss).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from almpc.systems.state import W

from .lstm import logged_windows
from .mlp import (
    NY,
    NZ,
    NetworkFields,
    network_input,
    network_output,
    next_state_from_output,
    validate_network_fields,
)

PER_STEP = 7  # a history step: w (3) and u (4)


def history_width(history: int) -> int:
    """Network input width of a model reading ``history`` past steps."""
    return NZ + PER_STEP * int(history)


def history_features(W_hist, U_hist) -> np.ndarray:
    """``(..., 7k)``: ``[w_{t-1}, u_{t-1}, ..., w_{t-k}, u_{t-k}]`` from ``W_hist (..., k, 3)``,
    ``U_hist (..., k, 4)`` ordered most recent first."""
    W_hist, U_hist = np.asarray(W_hist, float), np.asarray(U_hist, float)
    pairs = np.concatenate([W_hist, U_hist], axis=-1)
    return pairs.reshape(pairs.shape[:-2] + (-1,))


@dataclasses.dataclass(frozen=True, eq=False)
class HistoryMLP(NetworkFields):
    """Weights and normalisation of the history model (module doc), with a numpy forward pass.

    Attributes:
        weights, biases: as :class:`~almpc.models.mlp.DiscreteTimeMLP`, ``W_1 (H_1, 14 + 7k)``.
        input_mean, input_std ``(14 + 7k,)``; output_mean, output_std ``(10,)``.
        dt: model step [s]. history: ``k`` past steps read (>= 1).
        input_kind, vehicle, input_map: as the discrete model's.
    """

    history: int = 5
    input_kind: str = "thrust"
    vehicle: str = ""
    input_map: object = None

    def __post_init__(self):
        if int(self.history) != self.history or self.history < 1:
            raise ValueError(f"history: expected an integer >= 1 past steps, got {self.history}")
        object.__setattr__(self, "history", int(self.history))
        validate_network_fields(self, NY, n_in=history_width(self.history))

    def step(self, x, u, W_hist, U_hist) -> np.ndarray:
        """``x_{t+1}`` ``(..., 13)`` from ``x (..., 13)``, ``u (..., 4)`` and the register
        ``W_hist (..., k, 3)``, ``U_hist (..., k, 4)`` (most recent first)."""
        z = np.concatenate([network_input(x, u), history_features(W_hist, U_hist)], axis=-1)
        return next_state_from_output(x, network_output(self, z), True, "normalised", self.dt, "euler")

    def predict(self, X_hist, U_hist, x0, U) -> np.ndarray:
        """Open-loop prediction ``(n, T+1, 13)`` (``x0`` first), the LSTM's signature.

        Args:
            X_hist (n, L, 13), U_hist (n, L, 4): the logged steps before the start, oldest first
                (``L >= history``; only the last ``history`` are read).
            x0 (n, 13): the logged state at the start. U (n, T, 4): the inputs from the start on.
        """
        X_hist, U_hist = np.asarray(X_hist, float), np.asarray(U_hist, float)
        k = self.history
        if X_hist.shape[1] < k:
            raise ValueError(f"X_hist: expected at least history = {k} past steps, got {X_hist.shape[1]}")
        W_reg = X_hist[:, ::-1][:, :k, W]  # most recent first
        U_reg = U_hist[:, ::-1][:, :k]
        x, U = np.asarray(x0, float), np.asarray(U, float)
        out = [x]
        for j in range(U.shape[1]):
            x_next = self.step(x, U[:, j], W_reg, U_reg)
            W_reg = np.concatenate([x[:, None, W], W_reg[:, :-1]], axis=1)
            U_reg = np.concatenate([U[:, None, j], U_reg[:, :-1]], axis=1)
            x = x_next
            out.append(x)
        return np.stack(out, axis=1)

    def rollout_windows(self, x, u, starts, n_steps: int, step_every: int = 1) -> np.ndarray:
        """Predictions ``(n, n_steps+1, 13)`` from rows ``starts`` of a flight (the evaluation's hook;
        the register starts with the ``history`` logged rows before each start)."""
        return self.predict(*logged_windows(x, u, starts, n_steps, step_every, self.history))
