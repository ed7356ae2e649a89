"""Ensembles of discrete-time models merged into one network (beyond the paper; issue 14).

``K`` members ``h_i`` of the same depth (widths may differ) become one :class:`DiscreteTimeMLP`
whose *network output* is the mean of the members' de-normalised outputs

    o(x, u) = 1/K sum_i o_i(x, u),   o_i = (W_L,i phi_i + b_L,i) * output_std_i + output_mean_i

and whose step then adds the residual, normalises the quaternion and integrates the position as
every member does: ``v'``, ``w'`` are exactly the mean of the members' predictions, ``q'`` the
normalised mean of their raw quaternion outputs. Exact construction, no training:

- first layer: the members' rows stacked, each re-expressed in the merged input normalisation
  (``z_i = z_n * S / s_i + (M - m_i) / s_i`` for the merged mean/std ``M, S``);
- hidden layers: block-diagonal (member ``i`` only sees its own features);
- last layer: the members' columns side by side, each row scaled by ``s_o,i / (K S_o)``, the bias
  absorbing the members' output means.

So the MPC, its CasADi/ONNX/compiled views and the online learner (which adapts the merged last
layer over the concatenated features, ``sum_i H_i`` of them) take an ensemble as any other model.
Cost: the hidden layers are ``K`` times wider (dense, so ``K^2`` times the flops of a middle layer).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from .mlp import DiscreteTimeMLP

# fields every member must share (the step's structure); weights and normalisation may differ
SHARED_FIELDS = ("dt", "residual", "input_kind", "vehicle", "position_update", "frame",
                 "quaternion_output")


def _check_members(members: Sequence[DiscreteTimeMLP]) -> None:
    if len(members) < 2:
        raise ValueError(f"members: expected at least 2 discrete models, got {len(members)}")
    for i, m in enumerate(members):
        if type(m) is not DiscreteTimeMLP:
            raise ValueError(f"members[{i}]: expected a discrete model (DiscreteTimeMLP), "
                             f"got {type(m).__name__}")
    first = members[0]
    for i, m in enumerate(members[1:], start=1):
        for name in SHARED_FIELDS:
            if getattr(m, name) != getattr(first, name):
                raise ValueError(f"members[{i}].{name}: {getattr(m, name)!r}, but members[0] has "
                                 f"{getattr(first, name)!r} (an ensemble's members share it)")
        if _map_dict(m) != _map_dict(first):
            raise ValueError(f"members[{i}].input_map differs from members[0]'s (an ensemble's members "
                             "take the same inputs)")
        if len(m.weights) != len(first.weights):
            raise ValueError(f"members[{i}]: {len(m.weights)} layers, but members[0] has "
                             f"{len(first.weights)} (an ensemble's members have the same depth)")


def _map_dict(model):
    return None if model.input_map is None else model.input_map.to_dict()


def _block_diagonal(blocks: Sequence[np.ndarray]) -> np.ndarray:
    out = np.zeros((sum(b.shape[0] for b in blocks), sum(b.shape[1] for b in blocks)))
    r = c = 0
    for b in blocks:
        out[r:r + b.shape[0], c:c + b.shape[1]] = b
        r, c = r + b.shape[0], c + b.shape[1]
    return out


def merge_discrete(members: Sequence[DiscreteTimeMLP]) -> DiscreteTimeMLP:
    """One :class:`DiscreteTimeMLP` whose network output is the mean of ``members``' (module doc).

    Raises:
        ValueError: fewer than 2 members, a member that is not a plain discrete model, or members
            that differ in a shared field (:data:`SHARED_FIELDS`, ``input_map``) or in depth.
    """
    _check_members(members)
    k = len(members)
    in_mean = np.mean([m.input_mean for m in members], axis=0)
    in_std = np.mean([m.input_std for m in members], axis=0)
    out_mean = np.mean([m.output_mean for m in members], axis=0)
    out_std = np.mean([m.output_std for m in members], axis=0)

    first_w, first_b = [], []
    for m in members:  # z_n,i = z_n * S/s_i + (M - m_i)/s_i
        first_w.append(m.weights[0] * (in_std / m.input_std)[None, :])
        first_b.append(m.biases[0] + m.weights[0] @ ((in_mean - m.input_mean) / m.input_std))
    weights = [np.vstack(first_w)]
    biases = [np.concatenate(first_b)]
    for layer in range(1, len(members[0].weights) - 1):
        weights.append(_block_diagonal([m.weights[layer] for m in members]))
        biases.append(np.concatenate([m.biases[layer] for m in members]))
    scale = [(m.output_std / (k * out_std))[:, None] for m in members]
    weights.append(np.hstack([s * m.weights[-1] for s, m in zip(scale, members, strict=True)]))
    biases.append((np.mean([m.biases[-1] * m.output_std + m.output_mean for m in members], axis=0)
                   - out_mean) / out_std)
    return dataclasses.replace(members[0], weights=tuple(weights), biases=tuple(biases),
                               input_mean=in_mean, input_std=in_std,
                               output_mean=out_mean, output_std=out_std)


def mean_network_output(members: Sequence[DiscreteTimeMLP], x, u) -> np.ndarray:
    """The reference the merge is tested against: ``1/K sum_i o_i(x, u)`` ``(..., 10)``, each member's
    de-normalised network output computed on its own (in its own frame)."""
    outs = []
    for m in members:
        phi = m.features(x, u)
        outs.append((phi @ m.weights[-1].T + m.biases[-1]) * m.output_std + m.output_mean)
    return np.mean(outs, axis=0)
