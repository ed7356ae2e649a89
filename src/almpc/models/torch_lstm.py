"""PyTorch twin of :class:`almpc.models.lstm.LSTMDynamics` (training; same formula, tested to 1e-10)."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .lstm import LSTMDynamics
from .mlp import NY, NZ
from .torch_mlp import network_input, next_state_from_output


class TorchLSTMDynamics(nn.Module):
    """``nn.LSTMCell(14, H)`` and a linear head with the normalisation buffers of the numpy model."""

    def __init__(self, hidden_size: int = 64, *, dt: float, history: int = 10, input_kind: str = "thrust",
                 vehicle: str = "", dtype=torch.float32):
        super().__init__()
        if int(hidden_size) != hidden_size or hidden_size < 1:
            raise ValueError(f"hidden_size: expected an integer >= 1, got {hidden_size}")
        if not dt > 0:
            raise ValueError(f"dt: expected > 0 s, got {dt}")
        self.cell = nn.LSTMCell(NZ, int(hidden_size), dtype=dtype)
        self.head = nn.Linear(int(hidden_size), NY, dtype=dtype)
        for name, n in (("input_mean", NZ), ("input_std", NZ), ("output_mean", NY), ("output_std", NY)):
            self.register_buffer(name, (torch.zeros if name.endswith("mean") else torch.ones)(n, dtype=dtype))
        self.dt, self.history = float(dt), int(history)
        self.input_kind, self.vehicle = input_kind, vehicle

    @property
    def hidden_size(self) -> int:
        return self.cell.hidden_size

    def set_normalization(self, input_mean, input_std, output_mean, output_std) -> None:
        for name, value in (("input_mean", input_mean), ("input_std", input_std),
                            ("output_mean", output_mean), ("output_std", output_std)):
            buf = getattr(self, name)
            buf.copy_(torch.as_tensor(np.asarray(value, dtype=float), dtype=buf.dtype))

    def step_cell(self, x, u, state):
        z_n = (network_input(x, u) - self.input_mean) / self.input_std
        return self.cell(z_n, state)

    def next_state(self, x, h):
        o = self.head(h) * self.output_std + self.output_mean
        return next_state_from_output(x, o, True, "normalised", self.dt, "euler")

    def forward(self, X_hist, U_hist, x0, U):
        """As :meth:`LSTMDynamics.predict`: ``(n, L, 13), (n, L, 4), (n, 13), (n, T, 4) -> (n, T+1, 13)``."""
        n = x0.shape[0]
        state = (x0.new_zeros(n, self.hidden_size), x0.new_zeros(n, self.hidden_size))
        for j in range(X_hist.shape[1]):
            state = self.step_cell(X_hist[:, j], U_hist[:, j], state)
        x, out = x0, [x0]
        for k in range(U.shape[1]):
            state = self.step_cell(x, U[:, k], state)
            x = self.next_state(x, state[0])
            out.append(x)
        return torch.stack(out, dim=1)

    @classmethod
    def from_numpy_model(cls, model: LSTMDynamics, dtype=torch.float64) -> TorchLSTMDynamics:
        net = cls(model.hidden_size, dt=model.dt, history=model.history, input_kind=model.input_kind,
                  vehicle=model.vehicle, dtype=dtype)
        with torch.no_grad():
            for param, value in ((net.cell.weight_ih, model.W_ih), (net.cell.weight_hh, model.W_hh),
                                 (net.cell.bias_ih, model.b_ih), (net.cell.bias_hh, model.b_hh),
                                 (net.head.weight, model.W_out), (net.head.bias, model.b_out)):
                param.copy_(torch.as_tensor(value, dtype=dtype))
        net.set_normalization(model.input_mean, model.input_std, model.output_mean, model.output_std)
        return net

    def to_numpy_model(self) -> LSTMDynamics:
        def arr(t):
            return t.detach().cpu().to(torch.float64).numpy().copy()

        return LSTMDynamics(W_ih=arr(self.cell.weight_ih), W_hh=arr(self.cell.weight_hh),
                            b_ih=arr(self.cell.bias_ih), b_hh=arr(self.cell.bias_hh),
                            W_out=arr(self.head.weight), b_out=arr(self.head.bias),
                            input_mean=arr(self.input_mean), input_std=arr(self.input_std),
                            output_mean=arr(self.output_mean), output_std=arr(self.output_std),
                            dt=self.dt, history=self.history, input_kind=self.input_kind,
                            vehicle=self.vehicle)
