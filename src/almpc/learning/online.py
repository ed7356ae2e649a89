"""Online learning of the network's last layer from the forward error (paper, Sec. III-B).

At every control step the learner receives the previous estimate ``x_{t-1}``, the input applied
``u_{t-1}`` and the new estimate ``x_t``. It reports the paper's forward error

    L = || x_t - h(x_{t-1}, u_{t-1}; theta) ||^2            (13-dim state, q sign-aligned)

and updates the last layer ``(W (10, H), b (10,))``; the backbone ``phi`` stays frozen.

Both learners work in the network's *normalised output space*. The target that would make the
prediction exact is

    y*_t = ( [v_t, q_t, w_t] - r(x_{t-1}) - output_mean ) / output_std          (10,)

with ``r = [v, q (w >= 0), w]`` of ``x_{t-1}`` for a residual model and 0 otherwise, and ``q_t``
taken in the hemisphere of ``r``'s quaternion. The network's raw quaternion is normalised, so
every point of the ray ``s q_t`` is an exact prediction; the target takes the point of that ray
nearest the current raw prediction ``q_raw``, ``s = q_t . q_raw``, so that only the error in
direction (what the forward error sees) is penalised, not the raw norm. ``y = W phi + b`` is
linear in ``(W, b)``, so with the targets fixed at observation time the loss ``||y* - y||^2``
is a linear least-squares problem: its zero is a zero forward error, SGD on it is the paper's
update with a scale-free gradient, and recursive least squares solves it exactly.
For a heading-frame model (``frame="heading"``) both states are first expressed in the heading
frame of ``x_{t-1}``, where the network's output lives (rotations preserve the forward error).
Position is not in this loss (as in offline training): with ``position_update="trapezoid"`` the
predicted position depends on the last layer through ``v'``; the loss's zero (``v' = v_t``)
leaves only the integration rule's own position error, which the layer is not asked to absorb by
biasing ``v'``. The reported forward error uses the model's own step (trapezoid position included).

* :class:`SGDLastLayer` (the paper): a ring buffer of the last ``B`` transitions and one step
  ``theta <- theta - eta / B * sum_i grad ||y*_i - y_i||^2`` per control step,
  ``grad_W = -2 (y* - y) phi^T``, ``grad_b = -2 (y* - y)``; defaults ``B = 20``, ``eta = 2e-4``.
* :class:`RLSLastLayer` (beyond the paper): Bayesian linear regression on ``phi~ = [phi, 1]``
  with exponential forgetting. With the prior ``theta_j ~ N(theta0_j, r P0)`` for each output
  ``j`` and noise variance ``r`` (normalised units), the posterior after each observation is

      k = P phi~ / (lambda + phi~^T P phi~)
      Theta <- Theta + (y* - Theta phi~) k^T
      P <- (P - k phi~^T P) / lambda

  and the epistemic covariance of the output at a feature vector is ``r phi~^T P phi~`` per
  output (physical units: times ``output_std^2``). ``P`` is only divided by ``lambda`` while its
  trace is below the prior's, which stops the covariance wind-up that forgetting causes when the
  data do not excite every direction (hover).

* :class:`KalmanLastLayer` (beyond the paper, opt-in ``learner="kalman"``): a Kalman filter whose
  state is ``[W, b]`` per output under a mean-reverting random walk toward the offline layer
  (stationary covariance = the prior: bounded, no wind-up), measurement noise from the offline
  one-step residuals (scaled up where the features extrapolate beyond the training data's
  operating point), process noise from a tracking time (the MPC horizon), innovations clipped;
  ``epistemic_covariance(phi)`` as RLS's. docs/active_learning.md, "Why the paper's SGD is slow
  here", measures it against SGD.

Input-gain lock (SGD, beyond the paper, off by default): a step along ``phi`` that corrects the
prediction at an operating point also changes the model's input Jacobian ``dy/du = W dphi/du``
there, by an amount set by the features' geometry, not by the data (near a steady operating point
the buffer barely varies ``u``, so it cannot identify that Jacobian). Under slow mass growth this
drift took the shipped model's collective-thrust gain to ~1/3 of the true one and crashed the
vehicle (docs/active_learning.md, "Mass growth"). ``gain_lock`` projects each step onto the
directions that leave ``W dphi/du`` unchanged at the newest transition, along the collective
input ``(1, 1, 1, 1)`` ("collective") or along every input ("all"): the value at the operating
point is still fitted, the input gain stays the offline model's there. The Kalman learner has, on
by default in flights, a softer form: a trust region that keeps each input gain within 3 prior stds
of the offline model's (``gain_trust``; the lock costs mass growth ~3x its RMSE, the trust region
leaves the ordinary flights measured bit-identical but mass growth, 3-4 % better;
docs/active_learning.md, "Input gains: lock or trust region").

Guard rails (beyond the paper, on by default; ``guard=None`` is the paper's raw learner, bit for
bit): :class:`GuardRails` screens every transition before it reaches the buffer, rejects an update
that would make the last layer non-finite, and rolls the layer back when the learner diverges. Each
event is counted in ``learner.counters`` (:data:`LEARNER_COUNTERS`, cumulative since ``reset``);
docs/active_learning.md, "Guard rails", states the rules and their defaults.
"""

from __future__ import annotations

import dataclasses
import math

import numba as nb
import numpy as np

from almpc.models.heading_kernels import state_in_heading_frame, transition_in_heading_frame
from almpc.models.mlp import DiscreteTimeMLP, elu, elu_grad, network_input
from almpc.systems.state import NX, Q, V, W


def aligned_next_state(x_now, x_pred) -> np.ndarray:
    """``x_now`` with its quaternion sign chosen to match ``x_pred`` (``q`` and ``-q`` are one attitude)."""
    x_now = np.array(x_now, float)
    flip = np.sum(x_now[..., Q] * x_pred[..., Q], axis=-1) < 0
    x_now[..., Q] = np.where(flip[..., None], -x_now[..., Q], x_now[..., Q])
    return x_now


def forward_error(model: DiscreteTimeMLP, x_prev, u_prev, x_now, W_last=None, b_last=None) -> np.ndarray:
    """The paper's forward error ``||x_t - h(x_{t-1}, u_{t-1})||^2`` (``(...)``, mixed SI units)."""
    pred = model.step(x_prev, u_prev, W_last, b_last)
    return np.sum((aligned_next_state(x_now, pred) - pred) ** 2, axis=-1)


def _residual_base(model: DiscreteTimeMLP, x_prev) -> np.ndarray:
    """``r (..., 10)``: what a residual model adds to its de-normalised output (0 otherwise)."""
    q_prev = x_prev[..., Q]
    q_prev = np.where(q_prev[..., :1] < 0, -q_prev, q_prev)
    base = np.concatenate([x_prev[..., V], q_prev, x_prev[..., W]], axis=-1)
    return base if model.residual else np.zeros_like(base)


def normalised_target(model: DiscreteTimeMLP, x_prev, x_now, y_pred=None) -> np.ndarray:
    """``y* (..., 10)``: a normalised network output that maps ``x_prev`` exactly onto ``x_now``.

    ``y_pred (..., 10)``, the current normalised prediction, picks the point of the quaternion
    target's ray nearest to it (see module doc); without it the target quaternion is unit.
    """
    # a heading-frame model's output lives in the heading frame of x_prev: express x_now there
    x_now = model.to_network_frame(x_now, reference=x_prev)
    x_prev = model.to_network_frame(x_prev)
    base = _residual_base(model, x_prev)
    q_ref = x_prev[..., Q] if not model.residual else base[..., 3:7]
    q_now = x_now[..., Q]
    q_now = np.where(np.sum(q_now * q_ref, axis=-1, keepdims=True) < 0, -q_now, q_now)
    if y_pred is not None:
        raw = (np.asarray(y_pred, float) * model.output_std + model.output_mean + base)[..., 3:7]
        q_now = q_now * np.sum(q_now * raw, axis=-1, keepdims=True)
    o = np.concatenate([x_now[..., V], q_now, x_now[..., W]], axis=-1)
    return (o - base - model.output_mean) / model.output_std


GAIN_LOCKS = ("none", "collective", "all")
# input directions whose gain each lock keeps (columns, unit norm)
_LOCK_DIRECTIONS = {"collective": np.full((4, 1), 0.5), "all": np.eye(4)}


def feature_input_jacobian(model: DiscreteTimeMLP, x, u) -> np.ndarray:
    """``d phi / du (H, 4)`` of the last hidden activations at one state ``x (13,)`` and input ``u (4,)``
    (forward mode through the ELU layers of :meth:`DiscreteTimeMLP.features`; ``u`` is the last 4
    network inputs and is not rotated by the network frame)."""
    z = network_input(model.to_network_frame(np.asarray(x, float)), np.asarray(u, float))
    h = (z - model.input_mean) / model.input_std
    dh = np.zeros((h.size, 4))
    dh[-4:] = np.diag(1.0 / model.input_std[-4:])
    for w, b in zip(model.weights[:-1], model.biases[:-1], strict=True):
        a = w @ h + b
        h, dh = elu(a), elu_grad(a)[:, None] * (w @ dh)
    return dh


def gain_lock_basis(model: DiscreteTimeMLP, x, u, lock: str) -> np.ndarray:
    """Orthonormal ``(H, k)`` basis of the feature directions ``dphi/du d`` for the lock's input
    directions ``d`` at ``(x, u)``; a step ``dW`` with ``dW @ basis = 0`` keeps ``W dphi/du d``.
    ``k = 0`` for "none" (and for directions the features do not respond to)."""
    if lock not in GAIN_LOCKS:
        raise ValueError(f"gain_lock: expected one of {GAIN_LOCKS}, got {lock!r}")
    if lock == "none":
        return np.zeros((model.feature_dim, 0))
    C = feature_input_jacobian(model, x, u) @ _LOCK_DIRECTIONS[lock]
    U, s, _ = np.linalg.svd(C, full_matrices=False)
    keep = s > 1e-10 * s[0] if s[0] > 0 else np.zeros(s.size, bool)  # rank-deficient directions
    return np.ascontiguousarray(U[:, keep])


@nb.njit(cache=True, nogil=True)
def _lock_basis_compiled(h, D, hidden_W, hidden_b):
    """:func:`gain_lock_basis` compiled: forward-mode derivatives of the features along the input
    directions ``D (14, k)`` (already divided by the input std) at the normalised network input
    ``h (14,)``, then modified Gram-Schmidt (columns below 1e-10 of the largest are dropped)."""
    for layer in range(len(hidden_W)):
        a = hidden_W[layer] @ h + hidden_b[layer]
        dD = hidden_W[layer] @ D
        h = np.empty_like(a)
        for i in range(a.size):
            h[i] = a[i] if a[i] > 0 else math.expm1(a[i])
            g = 1.0 if a[i] > 0 else math.exp(a[i])
            for c in range(dD.shape[1]):
                dD[i, c] *= g
        D = dD
    H, k = D.shape
    largest = 0.0
    for c in range(k):
        largest = max(largest, math.sqrt(np.sum(D[:, c] ** 2)))
    out = np.zeros((H, k))
    m = 0
    for c in range(k):
        v = D[:, c].copy()
        for j in range(m):
            dot = 0.0
            for i in range(H):
                dot += out[i, j] * v[i]
            for i in range(H):
                v[i] -= dot * out[i, j]
        norm = math.sqrt(np.sum(v**2))
        if norm > 1e-10 * largest:
            out[:, m] = v / norm
            m += 1
    return np.ascontiguousarray(out[:, :m])


def _numpy_forward(model: DiscreteTimeMLP):
    """``(x, u, W, b) -> (phi, x_next)`` with the model's numpy forward pass."""
    def forward(x, u, W_last, b_last):
        phi = model.features(x, u)
        return phi, model.output_from_features(x, phi, W_last, b_last)

    return forward


@nb.njit(cache=True, nogil=True)
def _target_compiled(x_prev, x_now, y_pred, out_mean, out_std, residual):
    """:func:`normalised_target` for one transition, as compiled loops."""
    base = np.zeros(10)
    s_prev = -1.0 if x_prev[6] < 0 else 1.0
    if residual:
        for k in range(3):
            base[k] = x_prev[3 + k]
            base[7 + k] = x_prev[10 + k]
        for k in range(4):
            base[3 + k] = s_prev * x_prev[6 + k]
    q_ref = np.empty(4)
    for k in range(4):
        q_ref[k] = base[3 + k] if residual else x_prev[6 + k]
    dot = 0.0
    for k in range(4):
        dot += x_now[6 + k] * q_ref[k]
    sign = -1.0 if dot < 0 else 1.0
    q_now = np.empty(4)
    scale = 0.0
    for k in range(4):
        q_now[k] = sign * x_now[6 + k]
        scale += q_now[k] * (y_pred[3 + k] * out_std[3 + k] + out_mean[3 + k] + base[3 + k])
    o = np.empty(10)
    for k in range(3):
        o[k] = x_now[3 + k]
        o[7 + k] = x_now[10 + k]
    for k in range(4):
        o[3 + k] = q_now[k] * scale
    for k in range(10):
        o[k] = (o[k] - base[k] - out_mean[k]) / out_std[k]
    return o


@nb.njit(cache=True, nogil=True)
def _sgd_step_compiled(W, b, phi, target, n, lr, prior_weight, W0, b0, max_step, lock):
    """One step of :meth:`SGDLastLayer.observe` on the first ``n`` buffered rows, in place; ``lock
    (H, k)``: orthonormal feature directions the step is projected away from (``k = 0``: none)."""
    rows, H = W.shape
    dW = np.zeros((rows, H))
    db = np.zeros(rows)
    scale = -2.0 / n
    for i in range(n):
        for j in range(rows):
            r = target[i, j] - b[j]
            for h in range(H):
                r -= W[j, h] * phi[i, h]
            r *= scale
            db[j] += r
            for h in range(H):
                dW[j, h] += r * phi[i, h]
    norm2 = 0.0
    for j in range(rows):
        if prior_weight > 0:
            db[j] += 2.0 * prior_weight * (b[j] - b0[j])
            for h in range(H):
                dW[j, h] += 2.0 * prior_weight * (W[j, h] - W0[j, h])
        for c in range(lock.shape[1]):  # dW_j <- dW_j - (dW_j q_c) q_c^T
            dot = 0.0
            for h in range(H):
                dot += dW[j, h] * lock[h, c]
            for h in range(H):
                dW[j, h] -= dot * lock[h, c]
        norm2 += db[j] * db[j]
        for h in range(H):
            norm2 += dW[j, h] * dW[j, h]
    step = lr
    if max_step > 0 and lr * np.sqrt(norm2) > max_step:
        step = max_step / np.sqrt(norm2)
    for j in range(rows):
        b[j] -= step * db[j]
        for h in range(H):
            W[j, h] -= step * dW[j, h]


def _check_transition(x_prev, u_prev, x_now) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x_prev, u_prev, x_now = (np.asarray(a, float) for a in (x_prev, u_prev, x_now))
    if x_prev.shape != (NX,) or x_now.shape != (NX,) or u_prev.shape != (4,):
        raise ValueError(f"observe: expected x_prev (13,), u_prev (4,), x_now (13,); got "
                         f"{x_prev.shape}, {u_prev.shape}, {x_now.shape}")
    return x_prev, u_prev, x_now


LEARNER_COUNTERS = ("skipped_nonfinite", "skipped_implausible", "skipped_untrusted", "rejected_update",
                    "rolled_back", "lr_lowered", "lr_capped", "extrapolated_updates")
"""Keys of ``learner.counters`` (each cumulative since ``reset``):

* ``skipped_nonfinite``: transitions not learned from because ``x_prev``, ``u_prev`` or ``x_now``
  holds a NaN/inf, or the model itself predicts a non-finite state (NaN weights: its features
  are non-finite, or its offline last layer is);
* ``skipped_implausible``: transitions not learned from because a quaternion of ``x_prev`` or
  ``x_now`` is not near unit norm, or the reference layer's forward error on them is beyond
  :class:`GuardRails`' bound (an outlier estimate);
* ``skipped_untrusted``: transitions not learned from because the caller marked them untrusted (an
  estimate the loop rejected and replaced by a prediction);
* ``rejected_update``: updates computed but not applied because the new last layer would hold a
  non-finite value (the transition is dropped from the buffer too);
* ``rolled_back``: times the last layer was reset to the last good layer because the forward error
  diverged (or the current layer's prediction became non-finite), or to the offline layer because
  the current one predicted worse than it (:class:`GuardRails`, "Paired evidence");
* ``lr_lowered``: rollbacks after which a learner with a learning rate (SGD) steps at a lower one
  (:class:`GuardRails`' ``rollback_lr_factor``, down to ``min_lr_fraction``);
* ``lr_capped``: SGD steps taken at the stability cap instead of the (larger) rate
  (:class:`GuardRails`' ``stable_step``);
* ``extrapolated_updates``: Kalman filter updates whose features extrapolate (``rho > 1``, the
  noise scaled up: :meth:`KalmanLastLayer.noise_scale`); an event, not a failure, counted with
  or without guard rails; 0 for the other learners.
"""


@dataclasses.dataclass(frozen=True)
class GuardRails:
    """The learner's guard rails (all thresholds in forward-error units: the squared 13-dim state
    error of one model step, mixed SI units, as :func:`forward_error`).

    Screening (before a transition enters the buffer), in this order:

    1. non-finite: any NaN/inf in ``x_prev``, ``u_prev``, ``x_now`` -> skipped_nonfinite;
    2. quaternion: ``| ||q|| - 1 | > quaternion_tolerance`` for ``x_prev`` or ``x_now`` (a zero
       quaternion, an unnormalised estimate) -> skipped_implausible;
    3. outlier: the *reference layer's* forward error ``e_ref`` on the transition (the last good
       layer; the offline one until the first snapshot) exceeds ``max_forward_error``, or, after
       ``warmup`` accepted transitions, ``max(outlier_factor * scale, min_outlier_error)`` where
       ``scale`` is the exponential mean (window ``scale_window``) of ``e_ref`` over the accepted
       transitions -> skipped_implausible. The reference layer is used, not the learner's current
       one, so that a diverging learner shows up as divergence, not as implausible data;
    0. (first of all) untrusted: ``observe(..., trusted=False)`` -> skipped_untrusted.

    Divergence (after each accepted update): exponential means (window ``divergence_window``) of
    the current layer's forward error ``e`` (before its update) and of ``e_ref``. When
    ``mean(e) > divergence_factor * mean(e_ref)`` on ``divergence_steps`` consecutive accepted
    transitions, or the current layer's prediction is non-finite, the layer goes back to the
    reference layer and the buffer is emptied -> rolled_back. Every ``snapshot_every`` accepted
    transitions with ``mean(e) <= mean(e_ref)`` and no pending evidence (``S = S_off = 0``, below) the
    current layer becomes the reference ("last good") layer. A change of the world (a payload)
    raises ``e`` and ``e_ref`` alike: no rollback.

    Paired evidence (a CUSUM on the same transitions): both layers predict the same transition, so
    ``e - e_ref`` holds no part of the error both share (the estimate's noise, the input varying
    inside one model step, a state the network knows badly); the ratio of the means above does, and
    a shocked layer that flies the vehicle into such states keeps ``mean(e) / mean(e_ref)`` near 2
    (measured: docs/faults.md) while it is wrong on every transition. Per accepted transition
    ``z = clip((e - e_ref) / mean(e_ref), -cusum_clip, cusum_clip)`` (the excess in units of the
    reference's mean error: for Gaussian residuals the log-likelihood ratio of "the reference is
    right" over "the current layer is right" is ``(e - e_ref) / (2 sigma^2)``, this up to the
    constant ``2 sigma^2 / mean(e_ref)``), ``S <- max(0, S + z - cusum_drift)``; ``S >=
    cusum_threshold`` rolls back as above. ``cusum_drift = 0.5``: a current layer up to 1.5 times
    worse than the reference on each transition gathers no evidence (SGD noise, a Kalman layer
    chasing a swinging payload); ``cusum_clip = 6``: one transition adds at most 5.5, so an estimate
    jump the screening let through (it ends one transition and starts another) cannot roll back
    alone (<= 11); ``cusum_threshold = 20``: at least 4 transitions at the clip (40 ms at 100 Hz:
    a shocked layer flies violent commands from the 5th step on, measured), 40 at twice the
    reference's error. With ``cusum_offline = True`` (off by default, measured below) the same CUSUM
    runs against the *offline* layer's forward error ``e_off``
    (``S_off``, normalised by the exponential mean of ``e_off``): the offline network is never
    shocked and never replaced, while the reference can be (a shocked layer that happens to predict
    its first transitions no worse than the reference passes a snapshot, then flies the vehicle
    into states the offline layer predicts far better: measured on the circle, docs/faults.md);
    ``S_off >= cusum_threshold`` rolls the layer back to the offline one, which becomes the
    reference. A learner that adapts to a changed world predicts better than the offline layer, so
    ``S_off`` stays 0 there. On the shipped model's ordinary flights (payload, mass growth, the
    lemniscate; SGD and Kalman, 2 seeds) the largest ``S`` was 8.2 (SGD, lemniscate) and ``S_off``
    4.4 (docs/faults.md).
    Snapshots wait for ``S = S_off = 0``. Why ``cusum_offline`` is off: it rolls back every shock
    (24 of 24 fault-table flights, the reference-only rule 20), but in the 30-minute soak (SGD, Warped
    Ellipse, 89 faults) it rolled back 30 times (the reference-only rule 15, one per shock plus a few
    after ``lr_shock``), also in minutes with only estimate faults, the rate fell to its floor and
    the position RMSE per minute rose from 0.08-0.11 m to 0.11-0.21 m (docs/faults.md): a learned
    layer that is better than the offline one on the loop is worse in the states a fault leaves.

    Rate after a rollback (learners with a learning rate: SGD): each rollback multiplies the rate
    the learner steps at by ``rollback_lr_factor``, down to ``min_lr_fraction`` of its configured
    ``lr``, for the rest of the flight (``reset`` restores it) -> lr_lowered. Without it a rate
    beyond SGD's stability limit (lr 0.2 on the shipped model, whose ``||[phi, 1]||^2`` is 7-8:
    gradient descent on the batch loss is stable below about ``1 / ||[phi, 1]||^2``) diverges again
    right after each rollback. Halving reaches a stable rate within a few rollbacks while one
    rollback from another cause (a shocked layer) costs only half the rate; the floor (1/100: the
    next row of the paper's grid of rates) keeps a learner that keeps being rolled back learning;
    the rate never rises again in the flight (a rate that diverged once diverges again).

    Stability cap (SGD): the batch loss ``mean_i ||y*_i - W phi~_i||^2`` has curvature at most
    ``2 max_i ||phi~_i||^2`` (``phi~ = [phi, 1]``; plus ``2 mu`` with a prior weight), so a step
    ``eta <= stable_step / (max_i ||phi~_i||^2 + mu)`` corrects at most ``2 stable_step`` of the
    batch residual along any direction: it cannot overshoot (``stable_step <= 0.5``), and with
    ``stable_step = 0.1`` one step moves at most a fifth of the way, so even a batch of one
    transition is averaged over several steps instead of chased. A larger rate is capped there
    (-> lr_capped; None: no cap). On the shipped model (``||phi~||^2`` 7-8) the cap is ~0.012:
    lr 0.2 is above it, the paper's default 2e-4 60 times below, so ordinary flights are unchanged
    (bit for bit). Without the cap lr 0.2 makes the layer grow geometrically within a few steps,
    faster than the divergence rule can roll it back, and the MPC fails on the wild layer meanwhile
    (docs/faults.md, the lr 0.2 row: 0.5 crashed B = 1, 0.1 flies it).

    Defaults: chosen so that no guard fires on the shipped models' ordinary flights (measured in
    docs/active_learning.md, "Guard rails"); ``max_forward_error = 100`` is a state jump of norm 10
    (m/s, rad/s) in one model step, beyond any flight.
    """

    quaternion_tolerance: float = 0.1
    max_forward_error: float = 100.0
    outlier_factor: float = 1e3
    min_outlier_error: float = 0.25
    warmup: int = 20
    scale_window: int = 100
    divergence_factor: float = 4.0
    divergence_window: int = 20
    divergence_steps: int = 50
    snapshot_every: int = 50
    cusum_drift: float = 0.5
    cusum_clip: float = 6.0
    cusum_threshold: float = 20.0
    cusum_offline: bool = False
    rollback_lr_factor: float = 0.5
    min_lr_fraction: float = 0.01
    stable_step: float | None = 0.1

    def __post_init__(self):
        for name in ("rollback_lr_factor", "min_lr_fraction"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 < value <= 1):
                raise ValueError(f"GuardRails.{name}: expected a value in (0, 1], got {value!r}")
        if self.stable_step is not None and not (math.isfinite(self.stable_step) and self.stable_step > 0):
            raise ValueError(f"GuardRails.stable_step: expected a finite value > 0 or None (off), "
                             f"got {self.stable_step!r}")
        for name in ("quaternion_tolerance", "max_forward_error", "outlier_factor", "min_outlier_error",
                     "divergence_factor", "cusum_drift", "cusum_clip", "cusum_threshold"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"GuardRails.{name}: expected a finite value > 0, got {value!r}")
        for name in ("warmup", "scale_window", "divergence_window", "divergence_steps", "snapshot_every"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"GuardRails.{name}: expected an integer >= 1, got {value!r}")


_OK, _NONFINITE, _IMPLAUSIBLE = 0, 1, 2


@nb.njit(cache=True, nogil=True)
def _screen_compiled(x_prev, u_prev, x_now, q_tol):
    """0 (ok), 1 (a non-finite value) or 2 (a quaternion norm off unit by more than ``q_tol``)."""
    total = 0.0
    for k in range(x_prev.size):
        total += x_prev[k] + x_now[k]
    for k in range(u_prev.size):
        total += u_prev[k]
    if not math.isfinite(total):  # any NaN/inf makes the sum non-finite (finite overflow: also caught)
        return 1
    n_prev = math.sqrt(x_prev[6] ** 2 + x_prev[7] ** 2 + x_prev[8] ** 2 + x_prev[9] ** 2)
    n_now = math.sqrt(x_now[6] ** 2 + x_now[7] ** 2 + x_now[8] ** 2 + x_now[9] ** 2)
    if abs(n_prev - 1.0) > q_tol or abs(n_now - 1.0) > q_tol:
        return 2
    return 0


@nb.njit(cache=True, nogil=True)
def _finite_pair(a, b) -> bool:
    """Every value of the float arrays ``a`` and ``b`` finite (one compiled call)."""
    for v in a.flat:
        if not math.isfinite(v):
            return False
    for v in b.flat:
        if not math.isfinite(v):
            return False
    return True


@nb.njit(cache=True, nogil=True)
def _transition_error_compiled(x_now, pred) -> float:
    """:func:`_transition_error` as one compiled loop (equal to round-off)."""
    dot = 0.0
    for k in range(6, 10):
        dot += x_now[k] * pred[k]
    sign = -1.0 if dot < 0 else 1.0
    err = 0.0
    for k in range(x_now.size):
        d = (sign * x_now[k] if 6 <= k < 10 else x_now[k]) - pred[k]
        err += d * d
    return err


class _Guard:
    """State of one learner's :class:`GuardRails`: counters, running scales, the reference layer."""

    def __init__(self, rails: GuardRails):
        self.rails = rails
        self._a_scale = 1.0 / rails.scale_window
        self._a_div = 1.0 / rails.divergence_window

    def reset(self, layer: tuple) -> None:
        """``layer``: the learner's state to roll back to (copied), e.g. ``(W, b)`` or ``(theta, P)``."""
        self.counters = dict.fromkeys(LEARNER_COUNTERS, 0)
        self.good = tuple(a.copy() for a in layer)
        self.offline = tuple(a.copy() for a in layer)  # the offline layer (never replaced)
        self.good_is_offline = True  # the reference is the offline layer (e_off = e_ref)
        self.offline_finite = all(_finite_pair(a, a) for a in layer)  # False: a broken model file
        self.at_good = True      # the current layer equals the reference layer (skip its 2nd forward)
        self.accepted = 0
        self.scale = 0.0         # exponential mean of e_ref over accepted transitions
        self.mean_err = self.mean_ref = self.mean_off = 0.0
        self.streak = 0          # consecutive accepted transitions with mean(e) > factor mean(e_ref)
        self.evidence = 0.0      # CUSUM S of the paired excess (e - e_ref) / mean(e_ref)
        self.evidence_off = 0.0  # CUSUM S_off of (e - e_off) / mean(e_off)
        self.rate_scale = 1.0    # multiplier of the learning rate, lowered by rollbacks

    def screen(self, x_prev, u_prev, x_now, trusted: bool) -> bool:
        """True when the transition may be learned from; else counts why not."""
        if not trusted:
            self.counters["skipped_untrusted"] += 1
            return False
        code = _screen_compiled(x_prev, u_prev, x_now, self.rails.quaternion_tolerance)
        if code == _NONFINITE:
            self.counters["skipped_nonfinite"] += 1
        elif code == _IMPLAUSIBLE:
            self.counters["skipped_implausible"] += 1
        return code == _OK

    def plausible(self, err_ref: float) -> bool:
        """The outlier test on the reference layer's forward error (counts a failure)."""
        r = self.rails
        bound = r.max_forward_error
        if self.accepted >= r.warmup:
            bound = min(bound, max(r.outlier_factor * self.scale, r.min_outlier_error))
        if err_ref <= bound:  # (NaN: not plausible)
            return True
        self.counters["skipped_implausible"] += 1
        return False

    def record(self, err: float, err_ref: float, err_off: float) -> str:
        """Update the running means and the evidence with one accepted transition (the current,
        reference and offline layers' forward errors); returns where to roll back to: "" (nowhere),
        "reference" or "offline" (:class:`GuardRails`, "Divergence", "Paired evidence")."""
        self.accepted += 1
        a = self._a_scale if self.accepted > 1 else 1.0
        self.scale += a * (err_ref - self.scale)
        a = self._a_div if self.accepted > 1 else 1.0
        self.mean_err += a * (err - self.mean_err)
        self.mean_ref += a * (err_ref - self.mean_ref)
        r = self.rails
        if r.cusum_offline:
            self.mean_off += a * (err_off - self.mean_off)
        if self.mean_err > r.divergence_factor * self.mean_ref:
            self.streak += 1
        else:
            self.streak = 0
        self.evidence = self._cusum(self.evidence, err, err_ref, self.mean_ref)
        if r.cusum_offline:
            self.evidence_off = self._cusum(self.evidence_off, err, err_off, self.mean_off)
            if self.evidence_off >= r.cusum_threshold:
                return "offline"
        return "reference" if self.streak >= r.divergence_steps or self.evidence >= r.cusum_threshold else ""

    def _cusum(self, s: float, err: float, err_other: float, mean_other: float) -> float:
        """One CUSUM step of the paired excess ``(err - err_other) / mean_other`` (clipped)."""
        r = self.rails
        if err == err_other:  # (the same layer: z = 0, no division)
            return max(0.0, s - r.cusum_drift)
        z = min(max((err - err_other) / max(mean_other, 1e-300), -r.cusum_clip), r.cusum_clip)
        return max(0.0, s + z - r.cusum_drift)

    def offline_error(self, err_ref: float, predict) -> float:
        """``e_off``: ``err_ref`` while the reference is the offline layer, else the forward error
        of ``predict(*self.offline)`` (a callable of the offline state -> forward error); NaN
        (not computed) without ``cusum_offline``."""
        if not self.rails.cusum_offline:
            return math.nan
        return err_ref if self.good_is_offline else predict(*self.offline)

    def snapshot_due(self) -> bool:
        return (self.accepted % self.rails.snapshot_every == 0 and self.mean_err <= self.mean_ref
                and self.evidence == 0.0 and self.evidence_off == 0.0)

    def take_snapshot(self, layer: tuple) -> None:
        self.good = tuple(a.copy() for a in layer)
        self.mean_ref = self.mean_err
        self.at_good, self.good_is_offline = True, False

    def lower_rate(self) -> None:
        """After a rollback: ``rate_scale`` times ``rollback_lr_factor``, not below ``min_lr_fraction``
        (counted when it changed)."""
        r = self.rails
        scale = max(self.rate_scale * r.rollback_lr_factor, r.min_lr_fraction)
        if scale < self.rate_scale:
            self.rate_scale = scale
            self.counters["lr_lowered"] += 1

    def rolled_back(self, to_offline: bool = False) -> tuple:
        """Count a rollback; returns copies of the reference layer's state (``to_offline``: of the
        offline layer's, which becomes the reference)."""
        self.counters["rolled_back"] += 1
        if to_offline:
            self.good, self.good_is_offline, self.mean_ref = self.offline, True, self.mean_off
        self.mean_err, self.streak, self.at_good = self.mean_ref, 0, True
        self.evidence = self.evidence_off = 0.0
        return tuple(a.copy() for a in self.good)


def _transition_error(x_now, pred) -> float:
    return float(np.sum((aligned_next_state(x_now, pred) - pred) ** 2))


class _GuardedLearner:
    """What both online learners share: their guard rails (``self._guard``, a :class:`_Guard` or
    None) and the counters those keep."""

    _guard: _Guard | None

    @property
    def guard(self) -> GuardRails | None:
        return None if self._guard is None else self._guard.rails

    @property
    def counters(self) -> dict[str, int]:
        """:data:`LEARNER_COUNTERS` -> count since :meth:`reset` (all 0 without guard rails)."""
        return dict.fromkeys(LEARNER_COUNTERS, 0) if self._guard is None else dict(self._guard.counters)

    @property
    def rate_scale(self) -> float:
        """The multiplier of the learning rate that the guard rails' rollbacks set (1 without guard
        rails and before any rollback; :class:`GuardRails`, "Rate after a rollback")."""
        return 1.0 if self._guard is None else self._guard.rate_scale


class SGDLastLayer(_GuardedLearner):
    """Mini-batch SGD on the last layer, one step per observed transition (paper, eq. 3).

    Two optional safeguards, off by default (the paper has neither):

    * ``prior_weight`` ``mu``: the loss gets ``mu ||theta - theta_0||^2`` (``theta = [W, b]``, the
      offline last layer ``theta_0``), i.e. a Gaussian prior centred on the offline weights. On a
      fixed buffer SGD then converges to the ridge solution toward ``theta_0`` instead of the
      least-squares fit of the last ``B`` transitions, so transient disturbances (a payload's jerk)
      pull the layer only as far as they outweigh the offline data's prior; the paper's "competing
      updates" (future work) are the same problem. In normalised units ``mu`` is comparable with
      ``phi^T phi`` (features of order 1), so ``mu ~ 1e-2..1`` is a soft to firm pull.
    * ``max_step``: a trust region on one update, ``||Delta theta||_F <= max_step`` (the step is
      scaled down, direction kept); it bounds how far a single outlier transition can move the model.
    * ``gain_lock``: "collective" or "all" projects every step (prior pull included, before the
      trust region) so that the model's input Jacobian along those inputs is unchanged at the
      newest transition (module doc, "Input-gain lock").

    Args:
        model: the offline model; its last layer is the initial value (the model is not mutated).
        batch_size: ``B``, transitions kept in the ring buffer (>= 1).
        lr: learning rate ``eta`` (> 0) on the normalised-output loss.
        prior_weight: ``mu >= 0``, pull toward the offline last layer (0: off).
        max_step: ``> 0`` or None (off), largest Frobenius norm of one update.
        forward: optional ``(x (13,), u (4,), W, b) -> (phi (H,), x_next (13,))``, the same
            computation as the model's (e.g. the compiled ``FastModelUT.features_and_step``).
        output: optional ``(x (13,), phi (H,), W, b) -> x_next (13,)``, the prediction from
            ``forward``'s features under another last layer (the guard's reference layer; e.g.
            ``FastModelUT.step_from_features``); default ``model.output_from_features``.
        compiled: target and SGD step as compiled loops (the control loop; equal to the numpy
            reference to round-off, tested).
        gain_lock: "none" (the paper), "collective" or "all" (see above).
        guard: :class:`GuardRails` (default) or None: the paper's raw learner, which learns from
            whatever it is given (a NaN estimate makes the layer NaN for good).
    """

    def __init__(self, model: DiscreteTimeMLP, *, batch_size: int = 20, lr: float = 2e-4,
                 prior_weight: float = 0.0, max_step: float | None = None, forward=None,
                 compiled: bool = False, gain_lock: str = "none", guard: GuardRails | None = GuardRails(),
                 output=None):
        if int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(f"batch_size: expected an integer >= 1, got {batch_size}")
        if not lr > 0:
            raise ValueError(f"lr: expected > 0, got {lr}")
        if not prior_weight >= 0:
            raise ValueError(f"prior_weight: expected >= 0, got {prior_weight}")
        if max_step is not None and not max_step > 0:
            raise ValueError(f"max_step: expected > 0 or None, got {max_step}")
        if gain_lock not in GAIN_LOCKS:
            raise ValueError(f"gain_lock: expected one of {GAIN_LOCKS}, got {gain_lock!r}")
        self.model = model
        self.gain_lock = gain_lock
        # the compiled lock's constants: the input directions in normalised units, the hidden layers
        D = np.zeros((model.input_mean.size, 4))
        D[-4:] = np.diag(1.0 / model.input_std[-4:])
        self._lock_D = np.ascontiguousarray(D @ _LOCK_DIRECTIONS.get(gain_lock, np.zeros((4, 0))))
        self._hidden = (tuple(np.ascontiguousarray(w) for w in model.weights[:-1]),
                        tuple(np.ascontiguousarray(b) for b in model.biases[:-1]))
        self.batch_size = int(batch_size)
        self.lr = float(lr)
        self.prior_weight = float(prior_weight)
        self.max_step = None if max_step is None else float(max_step)
        self._forward = _numpy_forward(model) if forward is None else forward
        self._output = model.output_from_features if output is None else output
        self.compiled = bool(compiled)
        self._guard = _make_guard(guard)
        self.reset()

    def reset(self) -> None:
        """Back to the offline last layer, empty buffer, counters zero."""
        W0, b0 = self.model.last_layer
        self._W = W0.copy()
        self._b = b0.copy()
        H = self.model.feature_dim
        self._phi = np.zeros((self.batch_size, H))
        self._target = np.zeros((self.batch_size, W0.shape[0]))
        self._count = 0
        self.last_prediction = None
        if self._guard is not None:
            self._guard.reset((self._W, self._b))

    @property
    def last_layer(self) -> tuple[np.ndarray, np.ndarray]:
        """Current ``(W (10, H), b (10,))`` (copies)."""
        return self._W.copy(), self._b.copy()

    def set_last_layer(self, W, b) -> None:
        """Replace the current layer (the fault ``learner_shock``); the guard's last good layer and
        the buffer stay, so the guard rails judge the new layer like any update."""
        W, b = np.array(W, float), np.array(b, float)
        if W.shape != self._W.shape or b.shape != self._b.shape:
            raise ValueError(f"last layer: expected W {self._W.shape} and b {self._b.shape}, "
                             f"got {W.shape} and {b.shape}")
        self._W, self._b = W, b

    @property
    def num_buffered(self) -> int:
        return min(self._count, self.batch_size)

    def gradient(self, phi, target) -> tuple[np.ndarray, np.ndarray]:
        """Gradient of ``mean_i ||y*_i - (W phi_i + b)||^2 + mu ||(W, b) - (W_0, b_0)||^2`` at the
        current ``(W, b)``.

        ``phi (B, H)``, ``target (B, 10)`` -> ``(dW (10, H), db (10,))``.
        """
        resid = target - (phi @ self._W.T + self._b)
        scale = -2.0 / phi.shape[0]
        dW, db = scale * resid.T @ phi, scale * resid.sum(axis=0)
        if self.prior_weight > 0:
            W0, b0 = self.model.last_layer
            dW += 2.0 * self.prior_weight * (self._W - W0)
            db += 2.0 * self.prior_weight * (self._b - b0)
        return dW, db

    def _lock_basis(self, x, u) -> np.ndarray:
        """``(H, k)`` basis the step is projected away from (:func:`gain_lock_basis`)."""
        if self.gain_lock == "none":
            return np.zeros((self.model.feature_dim, 0))
        if not self.compiled:
            return gain_lock_basis(self.model, x, u, self.gain_lock)
        m = self.model
        x_n = x if m.frame == "world" else state_in_heading_frame(np.ascontiguousarray(x, dtype=float))
        h = (network_input(x_n, u) - m.input_mean) / m.input_std
        return _lock_basis_compiled(h, self._lock_D, *self._hidden)

    def loss(self, phi, target) -> float:
        """The loss :meth:`gradient` differentiates (for tests and diagnostics)."""
        resid = target - (phi @ self._W.T + self._b)
        W0, b0 = self.model.last_layer
        prior = np.sum((self._W - W0) ** 2) + np.sum((self._b - b0) ** 2)
        return float(np.mean(np.sum(resid**2, axis=1)) + self.prior_weight * prior)

    def observe(self, x_prev, u_prev, x_now, *, trusted: bool = True) -> float:
        """Add one transition, take one SGD step; returns the forward error before the step.

        The one-step prediction made before the step is kept in :attr:`last_prediction` ``(13,)``.
        With guard rails, a transition the guard skips (``trusted=False`` included) returns NaN
        when no forward error could be computed (non-finite, untrusted, bad quaternion) and leaves
        :attr:`last_prediction` None; without them ``trusted`` is ignored (the raw learner).
        """
        x_prev, u_prev, x_now = _check_transition(x_prev, u_prev, x_now)
        if self._guard is not None:
            return self._observe_guarded(x_prev, u_prev, x_now, trusted)
        phi, y, err = self._predict(x_prev, u_prev, x_now)
        self._learn(x_prev, u_prev, x_now, phi, y)
        return err

    def _predict(self, x_prev, u_prev, x_now) -> tuple[np.ndarray, np.ndarray, float]:
        """``phi (H,)``, normalised prediction ``y (10,)`` and forward error of the current layer."""
        phi, pred = self._forward(x_prev, u_prev, self._W, self._b)
        y = self._W @ phi + self._b
        self.last_prediction = pred
        return phi, y, _transition_error(x_now, pred)

    def _learn(self, x_prev, u_prev, x_now, phi, y) -> None:
        """Buffer the transition and take one SGD step (the paper's update, unguarded)."""
        slot = self._count % self.batch_size
        self._phi[slot] = phi
        lock = self._lock_basis(x_prev, u_prev)
        if self.compiled:
            m = self.model
            x_prev_n, x_now_n = ((x_prev, x_now) if m.frame == "world" else
                                 transition_in_heading_frame(x_prev, x_now))
            self._target[slot] = _target_compiled(x_prev_n, x_now_n, y, m.output_mean, m.output_std,
                                                  m.residual)
            self._count += 1
            W0, b0 = m.last_layer
            # the step works on new arrays: a compiled forward may cache per array object
            # (FastModelUT), and the guard keeps the previous layer to undo a rejected step
            W, b = self._W.copy(), self._b.copy()
            _sgd_step_compiled(W, b, self._phi, self._target, self.num_buffered, self._rate(),
                               self.prior_weight, W0, b0, -1.0 if self.max_step is None else self.max_step,
                               lock)
            self._W, self._b = W, b
            return
        self._target[slot] = normalised_target(self.model, x_prev, x_now, y)
        self._count += 1
        n = self.num_buffered
        dW, db = self.gradient(self._phi[:n], self._target[:n])
        if lock.shape[1]:
            dW = dW - (dW @ lock) @ lock.T
        step = self._rate()
        if self.max_step is not None:
            norm = step * float(np.sqrt(np.sum(dW**2) + np.sum(db**2)))
            if norm > self.max_step:
                step *= self.max_step / norm
        self._W = self._W - step * dW
        self._b = self._b - step * db

    def _rate(self) -> float:
        """The rate of this step on the buffered rows: ``lr`` (raw learner); with guard rails times
        the rollbacks' ``rate_scale`` and capped at the stability bound (:class:`GuardRails`)."""
        g = self._guard
        if g is None:
            return self.lr
        rate = self.lr * g.rate_scale
        if g.rails.stable_step is None:
            return rate
        phi = self._phi[:self.num_buffered]
        cap = g.rails.stable_step / (float(np.max(np.einsum("ij,ij->i", phi, phi))) + 1.0 + self.prior_weight)
        if rate > cap:
            g.counters["lr_capped"] += 1
            return cap
        return rate

    def _observe_guarded(self, x_prev, u_prev, x_now, trusted: bool) -> float:
        """:meth:`observe` behind the :class:`GuardRails` (same arithmetic when no guard fires)."""
        g = self._guard
        self.last_prediction = None
        if not g.screen(x_prev, u_prev, x_now, trusted):
            return float("nan")
        phi, pred = self._forward(x_prev, u_prev, self._W, self._b)
        y = self._W @ phi + self._b  # (as _predict: the same arithmetic as the raw learner)
        self.last_prediction = pred
        err = _transition_error_compiled(x_now, pred)
        if not math.isfinite(err) and not (g.offline_finite and _finite_pair(phi, phi)):
            g.counters["skipped_nonfinite"] += 1  # the model itself fails here: nothing to learn or undo
            return err
        err_ref = err if g.at_good else _transition_error_compiled(x_now, self._output(x_prev, phi, *g.good))
        if not g.plausible(err_ref):
            return err
        if not math.isfinite(err):  # finite data, a plausible reference, a non-finite prediction: diverged
            self._roll_back()
            return err
        err_off = math.nan if not g.rails.cusum_offline else g.offline_error(
            err_ref, lambda W, b: _transition_error_compiled(x_now, self._output(x_prev, phi, W, b)))
        saved = (self._W, self._b, self._count)  # _learn replaces the arrays (never writes into them)
        slot = self._count % self.batch_size
        rows = (self._phi[slot].copy(), self._target[slot].copy())
        self._learn(x_prev, u_prev, x_now, phi, y)
        if not _finite_pair(self._W, self._b):
            self._W, self._b, self._count = saved
            self._phi[slot], self._target[slot] = rows
            g.counters["rejected_update"] += 1
            return err
        g.at_good = False
        target = g.record(err, err_ref, err_off)
        if target:
            self._roll_back(target == "offline")
        elif g.snapshot_due():
            g.take_snapshot((self._W, self._b))
        return err

    def _roll_back(self, to_offline: bool = False) -> None:
        """Back to the guard's reference layer (``to_offline``: the offline layer) with an empty
        buffer (its data drove the divergence), at a lower rate (:class:`GuardRails`, "Rate after a
        rollback")."""
        self._W, self._b = self._guard.rolled_back(to_offline)
        self._guard.lower_rate()
        self._count = 0


class _PosteriorLastLayer(_GuardedLearner):
    """A learner whose state is a last layer ``_theta (10, H+1)`` and its covariance ``_P`` (RLS,
    Kalman): one guarded observe and one roll-back for both. Subclasses set ``model``, ``_output``
    (features -> prediction) and ``_update(x_prev, x_now, phi, u_prev) -> (theta, P)``."""

    def observe(self, x_prev, u_prev, x_now, *, trusted: bool = True) -> float:
        """One update (RLS) or filter step (Kalman); returns the forward error before it (guard rails:
        as SGDLastLayer.observe)."""
        x_prev, u_prev, x_now = _check_transition(x_prev, u_prev, x_now)
        if self._guard is not None:
            return self._observe_guarded(x_prev, u_prev, x_now, trusted)
        phi, err = self._predict(x_prev, u_prev, x_now)
        self._theta, self._P = self._update(x_prev, x_now, phi, u_prev)
        return err

    @property
    def last_layer(self) -> tuple[np.ndarray, np.ndarray]:
        return self._theta[:, :-1].copy(), self._theta[:, -1].copy()

    def _observe_guarded(self, x_prev, u_prev, x_now, trusted: bool) -> float:
        """:meth:`observe` behind the :class:`GuardRails` (same arithmetic when no guard fires)."""
        g = self._guard
        self.last_prediction = None
        if not g.screen(x_prev, u_prev, x_now, trusted):
            return float("nan")
        phi, err = self._predict(x_prev, u_prev, x_now)
        if not math.isfinite(err) and not (g.offline_finite and _finite_pair(phi, phi)):
            g.counters["skipped_nonfinite"] += 1
            return err
        if g.at_good:
            err_ref = err
        else:
            theta = g.good[0]
            pred_ref = self._output(x_prev, phi, theta[:, :-1], theta[:, -1])
            err_ref = _transition_error_compiled(x_now, pred_ref)
        if not g.plausible(err_ref):
            return err
        if not math.isfinite(err):
            self._roll_back()
            return err
        err_off = math.nan if not g.rails.cusum_offline else g.offline_error(
            err_ref, lambda theta0, _: _transition_error_compiled(
                x_now, self._output(x_prev, phi, theta0[:, :-1], theta0[:, -1])))
        theta, P = self._update(x_prev, x_now, phi, u_prev)
        if not _finite_pair(theta, P):
            g.counters["rejected_update"] += 1
            return err
        self._theta, self._P = theta, P
        g.at_good = False
        target = g.record(err, err_ref, err_off)
        if target:
            self._roll_back(target == "offline")
        elif g.snapshot_due():
            g.take_snapshot((self._theta, self._P))
        return err

    def _roll_back(self, to_offline: bool = False) -> None:
        self._theta, self._P = self._guard.rolled_back(to_offline)


class RLSLastLayer(_PosteriorLastLayer):
    """Recursive least squares (Bayesian last layer) with forgetting; exact for the linear layer.

    Args:
        model: the offline model; its last layer is the prior mean.
        forgetting: ``lambda`` in (0, 1]; the data's memory is about ``1 / (1 - lambda)`` steps.
        prior_variance: ``P0 = prior_variance * I`` (relative to the noise variance): how far the
            last layer may move from the offline one before data pull it back.
        noise_variance: ``r``, the variance of the normalised output noise, only used to scale
            :meth:`epistemic_covariance`.
        guard: :class:`GuardRails` (default) or None (the raw learner); the rollback restores the
            reference layer's ``Theta`` and ``P`` together.
    """

    def __init__(self, model: DiscreteTimeMLP, *, forgetting: float = 0.999, prior_variance: float = 1e-2,
                 noise_variance: float = 1e-2, guard: GuardRails | None = GuardRails()):
        if not 0 < forgetting <= 1:
            raise ValueError(f"forgetting: expected in (0, 1], got {forgetting}")
        if not prior_variance > 0:
            raise ValueError(f"prior_variance: expected > 0, got {prior_variance}")
        if not noise_variance > 0:
            raise ValueError(f"noise_variance: expected > 0, got {noise_variance}")
        self.model = model
        self._output = model.output_from_features  # the reference layer's prediction (guard)
        self.forgetting = float(forgetting)
        self.prior_variance = float(prior_variance)
        self.noise_variance = float(noise_variance)
        self._guard = _make_guard(guard)
        self.reset()

    def reset(self) -> None:
        """Back to the prior (offline layer, ``P0``), counters zero."""
        W0, b0 = self.model.last_layer
        self._theta = np.concatenate([W0, b0[:, None]], axis=1)  # (10, H+1)
        self._P = self.prior_variance * np.eye(W0.shape[1] + 1)
        self._trace_cap = float(np.trace(self._P))
        self.last_target = None
        self.last_prediction = None
        if self._guard is not None:
            self._guard.reset((self._theta, self._P))

    @property
    def covariance(self) -> np.ndarray:
        """``P ((H+1), (H+1))``: posterior covariance of each output's ``[w_j, b_j]`` over ``r``."""
        return self._P.copy()

    def epistemic_covariance(self, phi) -> np.ndarray:
        """Output covariance ``(10, 10)`` (diagonal, physical output units) at features ``phi (H,)``.

        Outputs share the features, so each output's variance is ``r phi~^T P phi~`` in normalised
        units; the cross-covariances between outputs are zero under the independent-prior model.
        """
        phi_t = np.append(np.asarray(phi, float), 1.0)
        var = self.noise_variance * float(phi_t @ self._P @ phi_t)
        return np.diag(var * self.model.output_std**2)

    def _predict(self, x_prev, u_prev, x_now) -> tuple[np.ndarray, float]:
        phi = self.model.features(x_prev, u_prev)
        pred = self.model.output_from_features(x_prev, phi, self._theta[:, :-1], self._theta[:, -1])
        self.last_prediction = pred
        return phi, _transition_error(x_now, pred)

    def _update(self, x_prev, x_now, phi, u_prev=None) -> tuple[np.ndarray, np.ndarray]:
        """The posterior ``(Theta, P)`` after one observation (new arrays, the raw update; RLS
        needs no ``u_prev``)."""
        phi_t = np.append(phi, 1.0)
        target = normalised_target(self.model, x_prev, x_now, self._theta @ phi_t)
        self.last_target = target  # (10,), kept for diagnostics and tests
        P_phi = self._P @ phi_t
        gain = P_phi / (self.forgetting + phi_t @ P_phi)
        theta = self._theta + np.outer(target - self._theta @ phi_t, gain)
        P = self._P - np.outer(gain, P_phi)
        P = 0.5 * (P + P.T)
        if np.trace(P) / self.forgetting <= self._trace_cap:
            P = P / self.forgetting
        return theta, P



def _make_guard(guard: GuardRails | None) -> _Guard | None:
    if guard is not None and not isinstance(guard, GuardRails):
        raise ValueError(f"guard: expected a GuardRails or None, got {type(guard).__name__}")
    return None if guard is None else _Guard(guard)


@nb.njit(cache=True, nogil=True)
def _kalman_predict_compiled(theta, P, theta0, P0, a):
    """Mean-reverting random walk of the last layer over one update, in place: ``theta_j <- theta0_j
    + a_j (theta_j - theta0_j)``, ``P_j <- a_j^2 P_j + (1 - a_j^2) diag(P0_j)``; ``theta (10, n)``,
    ``P (10, n, n)``, ``P0 (10, n)`` (the prior's diagonal), ``a (10,)``."""
    rows, n = theta.shape
    for j in range(rows):
        a2 = a[j] * a[j]
        for h in range(n):
            theta[j, h] = theta0[j, h] + a[j] * (theta[j, h] - theta0[j, h])
            for g in range(n):
                P[j, h, g] *= a2
            P[j, h, h] += (1.0 - a2) * P0[j, h]


@nb.njit(cache=True, nogil=True)
def _kalman_update_compiled(theta, P, phi_t, target, r, clip, r_est, r_floor, alpha):
    """One Kalman measurement update per output, in place; returns the number of clipped
    innovations. ``phi_t (n,)`` = ``[phi, 1]``, ``target (10,)``, ``r (10,)`` noise variances used
    (written: ``max(r_floor, r_est)`` after the estimate's update when ``alpha > 0``); each
    innovation is limited to ``clip`` times its predicted std (``clip <= 0``: no limit).
    ``r_est (10,)``: running innovation-based noise estimate ``mean(nu^2 - phi~^T P phi~)`` with
    weight ``alpha`` per update (in place)."""
    rows, n = theta.shape
    Pphi = np.empty(n)
    clipped = 0
    for j in range(rows):
        if alpha > 0:
            pp = 0.0
            pred = 0.0
            for h in range(n):
                acc = 0.0
                for g in range(n):
                    acc += P[j, h, g] * phi_t[g]
                pp += phi_t[h] * acc
                pred += theta[j, h] * phi_t[h]
            nu0 = target[j] - pred
            r_est[j] += alpha * (nu0 * nu0 - pp - r_est[j])
            r[j] = max(r_floor[j], r_est[j])
        S = r[j]
        pred = 0.0
        for h in range(n):
            acc = 0.0
            for g in range(n):
                acc += P[j, h, g] * phi_t[g]
            Pphi[h] = acc
            S += phi_t[h] * acc
            pred += theta[j, h] * phi_t[h]
        nu = target[j] - pred
        if clip > 0:
            lim = clip * math.sqrt(S)
            if nu > lim or nu < -lim:
                nu = lim if nu > 0 else -lim
                clipped += 1
        inv_s = 1.0 / S
        for h in range(n):
            k = Pphi[h] * inv_s
            theta[j, h] += k * nu
            for g in range(n):
                P[j, h, g] -= k * Pphi[g]
    return clipped


@nb.njit(cache=True, nogil=True)
def _kalman_lock_compiled(theta, P, theta_before, basis, tiny):
    """The gain lock as noise-free pseudo-measurements, in place: for each output ``j`` and each
    column ``c`` of ``basis (n-1, k)`` (feature directions ``dphi/du d``; the bias is not in them),
    condition ``(theta_j, P_j)`` on ``c . W_j = c . W_j,before`` (``theta_before``: the state before
    the measurement update). Sequential conditioning on each column is the joint one. Columns with
    ``c^T P_j c <= tiny`` (already locked) are skipped."""
    rows, n = theta.shape
    k = basis.shape[1]
    Pc = np.empty(n)
    for j in range(rows):
        for c in range(k):
            s = 0.0
            d = 0.0
            for h in range(n):
                acc = 0.0
                for g in range(n - 1):
                    acc += P[j, h, g] * basis[g, c]
                Pc[h] = acc
            for h in range(n - 1):
                s += basis[h, c] * Pc[h]
                d += basis[h, c] * (theta[j, h] - theta_before[j, h])
            if s <= tiny:
                continue
            inv_s = 1.0 / s
            for h in range(n):
                theta[j, h] -= Pc[h] * d * inv_s
                for g in range(n):
                    P[j, h, g] -= Pc[h] * Pc[g] * inv_s


@nb.njit(cache=True, nogil=True)
def _kalman_gain_trust_compiled(theta, P, theta0, basis, bound, tiny):
    """The gain trust region, in place; returns how many gains were held at their bound. For each
    output ``j`` and each column ``c`` of ``basis (n-1, k)`` (orthonormal feature directions
    ``dphi/du d``; the bias is not in them), the drift ``d = c . (W_j - W0_j)`` of the model's input
    gain from the offline layer ``theta0`` is limited to ``bound_j``: beyond it ``(theta_j, P_j)`` is
    conditioned (noise-free) on ``c . W_j = c . W0_j + sign(d) bound_j``. Columns are taken in turn
    with ``d`` recomputed; a conditioned gain stays exact (its variance is then 0, so later
    conditionings do not move it), one inside its bound can be moved out by them, hence repeated
    passes until one conditions nothing (at most ``k + 1``). Columns with ``c^T P_j c <= tiny`` are
    skipped."""
    rows, n = theta.shape
    k = basis.shape[1]
    Pc = np.empty(n)
    held = 0
    for j in range(rows):
        for _ in range(k + 1):
            changed = False
            for c in range(k):
                d = 0.0
                for h in range(n - 1):
                    d += basis[h, c] * (theta[j, h] - theta0[j, h])
                if -bound[j] <= d <= bound[j]:
                    continue
                excess = d - bound[j] if d > 0 else d + bound[j]
                s = 0.0
                for h in range(n):
                    acc = 0.0
                    for g in range(n - 1):
                        acc += P[j, h, g] * basis[g, c]
                    Pc[h] = acc
                for h in range(n - 1):
                    s += basis[h, c] * Pc[h]
                if s <= tiny:
                    continue
                held += 1
                changed = True
                inv_s = 1.0 / s
                for h in range(n):
                    theta[j, h] -= Pc[h] * excess * inv_s
                    for g in range(n):
                        P[j, h, g] -= Pc[h] * Pc[g] * inv_s
            if not changed:
                break
    return held


def reference_features(model: DiscreteTimeMLP) -> np.ndarray:
    """``phi (H,)`` at the training data's mean network input (normalised input 0): the operating
    point at which :class:`KalmanLastLayer` sets its prior's output variance."""
    h = np.zeros(model.input_mean.size)
    for w, b in zip(model.weights[:-1], model.biases[:-1], strict=True):
        h = elu(w @ h + b)
    return h


def output_noise_std(v_rmse: float, attitude_rmse_rad: float, w_rmse: float) -> np.ndarray:
    """``(10,)`` per-output noise std in the network's physical output units ``[v (3) m/s, q (4),
    w (3) rad/s]`` from one-step RMSEs: per component of ``v`` and ``w`` (component RMSE), and
    ``attitude_rmse / (2 sqrt 3)`` for each quaternion component (a rotation error of angle ``a``
    moves each imaginary component by about ``a / 2`` shared over 3 axes; the same value for
    ``q_w``, whose first-order error is 0, so that no output is trusted without bound)."""
    for name, value in (("v_rmse", v_rmse), ("attitude_rmse_rad", attitude_rmse_rad), ("w_rmse", w_rmse)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name}: expected a finite value > 0, got {value!r}")
    q = attitude_rmse_rad / (2.0 * math.sqrt(3.0))
    return np.array([v_rmse] * 3 + [q] * 4 + [w_rmse] * 3, float)


class InnovationMonitor:
    """Windowed test of the Kalman filter's normalised innovations squared (NIS) against their own
    stationary level, per output.

    Each update adds ``nis_j = nu_j^2 / S_j`` (innovation ``nu`` before the clip, predicted variance
    ``S_j = phi~^T P_j phi~ + r_j``); every ``window`` updates the block's mean ``m_j`` is tested and
    the block cleared. The test is relative: ``R_j = m_j / B_j`` against ``B_j``, the mean NIS of the
    blocks before it (their running mean, an exponential one over ``baseline`` updates once that many
    were seen). A filter whose noise model is right has ``nis ~ chi^2(1)`` and ``B -> 1``, and the
    ratio of the two means is ``F(d, d_B)``-distributed, ``d = window / lag`` and ``d_B`` the
    baseline's samples over ``lag`` (``lag`` consecutive transitions overlap, so a block holds
    ``window / lag`` independent samples: conservative for independent innovations); the test
    rejects above the ``1 - false_alarm`` quantile. Relative because the offline noise a filter is
    given need not be its closed-loop level (measured on the shipped model in hover: mean NIS
    0.02-0.08, docs/active_learning.md), and what signals a changed world is a rise of the
    innovations above the filter's own level. The baseline takes each block's mean capped at the
    threshold times ``B`` (an alarm moves it no more than a block at the limit): a lasting rise of
    the noise becomes the new level within about ``baseline`` updates.

    Args:
        n_out: outputs (10).
        window: updates per block (>= lag).
        lag: transitions per model step (>= 1).
        false_alarm: in (0, 1), the test's size per output and block.
        baseline: updates of the baseline's memory (>= window).

    Counters since :meth:`reset`: ``tests`` (outputs x blocks tested), ``alarms`` (rejected).
    """

    def __init__(self, n_out: int, window: int, lag: int, false_alarm: float, baseline: int):
        if int(window) != window or window < lag:
            raise ValueError(f"window: expected an integer number of updates >= lag ({lag}), got {window}")
        if not 0 < false_alarm < 1:
            raise ValueError(f"false_alarm: expected in (0, 1), got {false_alarm!r}")
        if int(baseline) != baseline or baseline < window:
            raise ValueError(f"baseline: expected an integer number of updates >= window ({window}), "
                             f"got {baseline}")
        self.n_out, self.window, self.lag = int(n_out), int(window), int(lag)
        self.false_alarm = float(false_alarm)
        self.dof = self.window / self.lag
        self.max_blocks = max(1, int(baseline) // self.window)  # the baseline's memory in blocks
        self._thresholds: dict[int, float] = {}
        self.reset()

    def reset(self) -> None:
        self._sum = np.zeros(self.n_out)
        self._count = 0
        self._blocks = 0
        self.level = np.ones(self.n_out)  # B (n_out,): the baseline mean NIS
        self.tests = 0
        self.alarms = 0

    def threshold(self, blocks: int) -> float:
        """The ``1 - false_alarm`` quantile of ``F(d, blocks d)`` (a baseline of ``blocks`` blocks)."""
        if blocks not in self._thresholds:
            from scipy.stats import f

            self._thresholds[blocks] = float(f.ppf(1.0 - self.false_alarm, self.dof, blocks * self.dof))
        return self._thresholds[blocks]

    def add(self, nis) -> tuple[np.ndarray, np.ndarray] | None:
        """Add one update's ``nis (n_out,)``; at the end of a block with a baseline before it return
        ``(alarm (n_out,) bool, ratio (n_out,))`` (``R = m / B``) and clear it, else None."""
        self._sum += nis
        self._count += 1
        if self._count < self.window:
            return None
        mean = self._sum / self._count
        self._sum = np.zeros(self.n_out)
        self._count = 0
        if self._blocks == 0:  # the first block is the baseline
            self.level = np.maximum(mean, 1e-300)
            self._blocks = 1
            return None
        blocks = min(self._blocks, self.max_blocks)
        thr = self.threshold(blocks)
        ratio = mean / self.level
        alarm = ratio > thr
        self.tests += self.n_out
        self.alarms += int(np.sum(alarm))
        self._blocks += 1
        weight = 1.0 / min(self._blocks, self.max_blocks)
        capped = np.minimum(mean, thr * self.level)
        self.level = np.maximum(self.level + weight * (capped - self.level), 1e-300)
        return alarm, ratio


def inflation_toward_prior(P, P0_diag, phi_t, S, ratio, tiny: float) -> float:
    """Covariance matching (Mehra) bounded by the prior, for one output: the ``beta`` in [0, 1] of
    ``P' = (1 - beta) P + beta diag(P0)`` that makes the predicted innovation variance at ``phi_t``
    ``ratio`` times ``S`` (the rise of the innovations the last block showed, :class:`InnovationMonitor`),
    ``beta = (ratio - 1) S / phi~^T (P0 - P) phi~``, clipped to [0, 1] (1: back to the prior, the
    filter's state at ``t = 0``; 0 when ``phi~^T (P0 - P) phi~ <= tiny``: already at the prior, or
    ``ratio <= 1``). ``P (n, n)`` with ``P <= diag(P0)`` (Loewner), so ``P'`` stays between ``P`` and
    the prior."""
    headroom = float(phi_t @ (P0_diag * phi_t) - phi_t @ P @ phi_t)
    if headroom <= tiny or not ratio > 1.0:
        return 0.0
    return min(1.0, (ratio - 1.0) * float(S) / headroom)


ADAPT_INFLATIONS = ("prior", "bias")
# outputs the innovation test watches: every one, or the velocity and body-rate outputs (whose
# noise is a measured one-step RMSE) without the quaternion's, whose noise is a convention
# (output_noise_std: q_w's first-order error is 0)
ADAPT_OUTPUTS = {"all": tuple(range(10)), "v_w": (0, 1, 2, 7, 8, 9)}


def bias_inflation(P, P0_diag, S, ratio, tiny: float) -> float:
    """Covariance matching along the bias only, for one output: the ``gamma >= 0`` of ``P' = P +
    gamma e e^T`` (``e`` the bias's unit vector; ``phi~`` has 1 there, so the predicted innovation
    variance grows by ``gamma``) that makes it ``ratio`` times ``S``, ``gamma = (ratio - 1) S``, at
    most ``1 / e^T (P0 - P)^+ e``, the largest step with ``P' <= diag(P0)`` (Loewner; eigenvalues of
    ``P0 - P`` below ``tiny`` are taken as ``tiny``, so ``P'`` exceeds the prior by at most ``tiny``).
    The rise of the innovations is attributed to an offset (a force: mass, payload, wind), which
    changes none of the model's Jacobians; the weights keep their covariance."""
    if not ratio > 1.0:
        return 0.0
    lam, V = np.linalg.eigh(np.diag(P0_diag) - P)
    c2 = V[-1] ** 2                                               # e's components on the eigenvectors
    bound = 1.0 / float(np.sum(c2 / np.maximum(lam, tiny)))
    return min((ratio - 1.0) * float(S), bound)


class KalmanLastLayer(_PosteriorLastLayer):
    """Kalman filter on the last layer (beyond the paper): the weights are the state, a
    mean-reverting random walk their dynamics, each transition's normalised target a measurement.

    Model, per output ``j`` of the normalised output (the 10 outputs share the features and are
    independent a priori), with ``phi~ = [phi, 1]`` and ``theta_j = [W_j, b_j]``:

        theta_j,t = theta0_j + a (theta_j,t-1 - theta0_j) + w_t,   w_t ~ N(0, (1 - a^2) P0_j)
        y*_j,t    = theta_j,t . phi~_t + e_t,                      e_t ~ N(0, r_j)

    ``theta0`` is the offline layer, ``P0_j = diag(p_w I, p_b)`` the prior, ``a_j`` the decay per
    update (from ``tracking_time``, or ``exp(-dt / memory)``).
    The stationary covariance of the weights is ``P0``: without data ``P`` relaxes to the prior (never
    beyond it: no covariance wind-up, unlike RLS forgetting) and the mean to the offline layer, so
    the layer cannot drift far where the data do not excite it; where they do, the posterior follows
    the data within about ``sqrt(r / q)`` updates. With ``memory = inf`` (no process noise) this is the exact
    Bayesian linear regression posterior of the prior and the targets (tested to 1e-9).

    Defaults, each by a rule (docs/active_learning.md, "Kalman last layer"):

    * prior: output std ``prior_std = 1`` normalised unit (one std of that output over the
      training data) on the bias, ``p_b = prior_std^2``, and ``weight_fraction = 0.01`` of that
      variance on the weights at :func:`reference_features`, ``p_w = 0.01 prior_std^2 / |phi_ref|^2``:
      closed-loop data near an operating point identify an offset well and the model's Jacobians
      hardly at all, and the weights are what change the Jacobians the MPC plans with; the bias
      (a force: mass, payload, wind) changes none. Measured: with half the variance on the weights
      the filter drifted and crashed an Adaptive hover within 10 s (docs/active_learning.md);
    * noise: ``r_j = lag (noise_std_j / output_std_j)^2``: ``noise_std`` (physical output units,
      :func:`output_noise_std`) is what the offline model leaves unexplained (its one-step
      validation RMSE); ``lag`` consecutive transitions overlap (a 50 ms model step observed every
      10 ms shares 4/5 of its interval with the previous one), so each carries 1/lag of new
      information;
    * ``tracking_time = 1 s`` (the controller passes its MPC horizon): the process noise of each
      output is set so that the filter's steady-state time constant on the bias is the horizon,
      ``q_j = r_j K^2 / (1 - K)`` with ``K = dt_update / tracking_time`` (the steady-state gain of a
      scalar random walk), ``a_j^2 = 1 - q_j / p_b``. The MPC holds the learned correction over its
      horizon, so the correction should be what persists over that time: a force that changes
      faster (a swinging payload's cable tension) is averaged, not chased. From the prior the filter
      still converges as a running mean (posterior variance ~ r / n) until it reaches that steady
      state after ~1 / K updates, so a constant offset is learned within the first fraction of a
      second. ``memory`` [s] replaces the rule by one decay ``exp(-dt / memory)`` for every output;
    * ``innovation_clip = 3``: each innovation is limited to 3 std of its predicted std
      ``sqrt(phi~^T P_j phi~ + r_j)`` (a Huber-type trust region: one outlier transition moves the
      prediction at its features by at most 3 of its prior std);
    * ``extrapolation_power = 2``: a transition's noise is ``r_j rho``, ``rho = max(1, |phi|^2 /
      |phi_ref|^2) ^ 2`` (:meth:`noise_scale`). The weights' prior share of the output variance at
      ``phi`` grows as ``|phi|^2`` (``p_w |phi|^2``), and so does the part of the target a linear
      last layer cannot explain where the network extrapolates. With power 1 the weights'
      information per transition (``p_w |phi|^2 / (r rho)``) stays what it is at ``phi_ref``; with
      power 2 it falls as ``|phi_ref|^2 / |phi|^2`` beyond it: the filter's confidence gained from a
      transition shrinks where the features extrapolate, so a run of transitions far from the
      training data's operating point cannot rewrite the layer. Measured (docs/active_learning.md,
      "Where the features extrapolate"): without it the payload circle's seed 0 crashed at 5 s
      (frozen at 2.3 s, the same flight completed); power 1 flies the payload circle (seeds 0-2)
      but mass growth crashes at +150 g (3 of 3), power 2 flies both. Counted as
      ``extrapolated_updates``; 0 turns it off;
    * ``noise_window = None`` (off): with a window [s], ``r_j = max(floor, mean(nu^2 - phi~^T P_j
      phi~))`` over that window of innovations ``nu`` (innovation-based noise estimate; the floor is
      the rule above);
    * ``adapt_window = None`` (off): innovation-adaptive covariance. Every ``adapt_window`` [s] the
      mean normalised innovation squared ``nu_j^2 / S_j`` of each output is tested against the
      filter's own level of the last ``adapt_baseline`` [s] (:class:`InnovationMonitor`: an F test of
      size ``adapt_false_alarm`` per output and window, the ``lag`` overlap counted as ``window /
      lag`` independent samples). An output whose test rejects (the world changed faster than the
      process noise allows: a payload, a wind step) has its covariance moved toward the prior,
      ``P_j <- (1 - beta) P_j + beta P0_j``, with ``beta`` the covariance-matching factor that makes
      the predicted innovation variance at the current features the block's rise ``R_j`` times
      ``S_j`` (:func:`inflation_toward_prior`, at most 1: the prior), before that transition's
      measurement update: the filter then re-converges from (at most) its prior, as from ``t = 0``.
      ``P`` never exceeds ``P0`` (it stays between ``P`` and the prior), and in stationary flight the
      measurement updates and the mean reversion bring it back to its steady state with no decay
      parameter of their own. Counted: ``innovation_tests``,
      ``innovation_alarms``, ``covariance_inflations`` (alarms with ``beta > 0``); ``last_nis (10,)``.
      Measured against it off (docs/active_learning.md, "Innovation-adaptive covariance"): faster
      after a wind step and a payload attachment, a higher millimetre floor after the wind step;
      by the rule stated there before the numbers, not the default.

    Args:
        model: the offline model; its last layer is the prior mean (not mutated).
        noise_std: ``(10,)`` > 0, physical output units (:func:`output_noise_std`).
        lag: transitions observed per model step (``model.dt / control period``), >= 1.
        tracking_time: [s] > 0, the steady-state time constant of the bias (rule above).
        memory: [s] > 0 or None (default: from ``tracking_time``): one mean-reversion time constant
            for every parameter instead (``inf``: no process noise, the batch posterior).
        prior_std: >= 0, one or per output, the bias's prior std [normalised units].
        weight_fraction: in [0, 1], the weights' share of the prior output variance at
            :func:`reference_features` (relative to the bias's).
        innovation_clip: > 0 or None (off), innovations are limited to this many predicted stds.
        noise_window: [s] > 0 or None (off), window of the innovation-based noise estimate.
        adapt_window: [s] > 0 or None (off), block of the innovation test (rule above); at least one
            model step (``lag`` updates).
        adapt_false_alarm: in (0, 1), the innovation test's size per output and block.
        adapt_baseline: [s] > 0, memory of the innovation test's baseline level (at least one block).
        adapt_inflate: "prior" (default: every parameter toward the prior, :func:`inflation_toward_prior`)
            or "bias" (the bias's variance only, :func:`bias_inflation`: the weights, and with them
            the model's Jacobians, keep their covariance).
        adapt_outputs: "all" (default) or "v_w": the outputs the innovation test watches
            (:data:`ADAPT_OUTPUTS`; "v_w" leaves out the quaternion's, whose noise is a convention,
            :func:`output_noise_std`).
        extrapolation_power: finite >= 0, exponent of the noise scale ``rho`` (rule above; 0: off).
        gain_lock: "none" (default), "collective" or "all": after each update, condition the filter
            on the model's input gain ``W dphi/du d`` at the transition being unchanged (noise-free
            pseudo-measurements; :class:`SGDLastLayer`'s lock as a Bayesian constraint, so ``P``
            loses its variance along those directions too and the mean reversion restores it).
        gain_trust: > 0 or None (off, the class default; flights use ``ActiveLearningOptions``'s
            3, docs/active_learning.md "Input gains: lock or trust region"): trust region on the
            input gains, in prior stds. After each update (and the lock), along each orthonormal
            direction ``c`` of ``dphi/du`` at the transition (all four inputs), the gain ``c . W_j``
            may differ from the offline layer's by at most ``gain_trust sqrt(p_w_j)`` (the prior std
            of that gain, ``c`` unit); beyond it the filter is conditioned on the gain at the bound
            (noise-free, as the lock). Inside the prior's ``gain_trust``-std range the gains follow
            the data as without it; counted as ``gain_trust_updates`` (updates with a gain held).
        forward, output, compiled: as :class:`SGDLastLayer` (the compiled forward pass, the guard's
            second prediction, compiled target and filter steps; equal to numpy to round-off).
        guard: :class:`GuardRails` (default) or None (raw); a rollback restores ``theta`` and ``P``.
    """

    def __init__(self, model: DiscreteTimeMLP, *, noise_std, lag: int = 1, tracking_time: float = 1.0,
                 memory: float | None = None,
                 prior_std: float = 1.0, weight_fraction: float = 0.01, innovation_clip: float | None = 3.0,
                 noise_window: float | None = None, gain_lock: str = "none",
                 extrapolation_power: float = 2.0, gain_trust: float | None = None,
                 adapt_window: float | None = None, adapt_false_alarm: float = 1e-4,
                 adapt_baseline: float = 5.0, adapt_inflate: str = "prior", adapt_outputs: str = "all",
                 forward=None, output=None, compiled: bool = False, guard: GuardRails | None = GuardRails()):
        noise_std, n_out = np.asarray(noise_std, float), model.output_std.size
        if noise_std.shape != (n_out,) or not np.all(np.isfinite(noise_std) & (noise_std > 0)):
            raise ValueError(f"noise_std: expected {n_out} finite values > 0, got {noise_std}")
        if int(lag) != lag or lag < 1:
            raise ValueError(f"lag: expected an integer >= 1, got {lag}")
        if memory is not None and not memory > 0:
            raise ValueError(f"memory: expected > 0 s (inf: no mean reversion) or None, got {memory}")
        if not (math.isfinite(tracking_time) and tracking_time > 0):
            raise ValueError(f"tracking_time: expected a finite value > 0 s, got {tracking_time}")
        prior_std = np.broadcast_to(np.asarray(prior_std, float), (model.output_std.size,)).copy()
        if not np.all(np.isfinite(prior_std) & (prior_std >= 0)) or not np.any(prior_std > 0):
            raise ValueError(f"prior_std: expected finite values >= 0 (one or per output), not all 0, "
                             f"got {prior_std}")
        if innovation_clip is not None and not innovation_clip > 0:
            raise ValueError(f"innovation_clip: expected > 0 or None, got {innovation_clip}")
        self.model = model
        self.lag, self.prior_std = int(lag), prior_std
        self.memory = None if memory is None else float(memory)
        self.tracking_time = float(tracking_time)
        self.innovation_clip = None if innovation_clip is None else float(innovation_clip)
        if noise_window is not None and not noise_window > 0:
            raise ValueError(f"noise_window: expected > 0 s or None, got {noise_window}")
        self.noise_window = None if noise_window is None else float(noise_window)
        if not (math.isfinite(extrapolation_power) and extrapolation_power >= 0):
            raise ValueError(f"extrapolation_power: expected a finite value >= 0, "
                             f"got {extrapolation_power!r}")
        self.extrapolation_power = float(extrapolation_power)
        self.noise_floor = lag * (noise_std / model.output_std) ** 2  # r (10,), normalised
        # innovation-based noise estimate: weight per update (0: off, r stays the floor)
        self._alpha = 0.0 if noise_window is None else min(1.0, model.dt / lag / self.noise_window)
        phi_ref = reference_features(model)
        self._phi_ref_sq = max(float(phi_ref @ phi_ref), 1e-12)
        W0, b0 = model.last_layer
        n = W0.shape[1] + 1
        if not 0 <= weight_fraction <= 1:
            raise ValueError(f"weight_fraction: expected in [0, 1], got {weight_fraction}")
        self.weight_fraction = float(weight_fraction)
        p_w = weight_fraction * prior_std**2 / max(float(phi_ref @ phi_ref), 1e-12)     # (10,)
        self._P0 = np.ascontiguousarray(np.column_stack([np.repeat(p_w[:, None], n - 1, axis=1),
                                                         prior_std**2]))
        self._theta0 = np.ascontiguousarray(np.concatenate([W0, b0[:, None]], axis=1))
        dt_update = model.dt / lag
        if self.memory is not None:
            self.decay = np.full(W0.shape[0], math.exp(-dt_update / self.memory))
        else:  # steady-state bias gain K: process noise q = r K^2 / (1 - K), at most the prior
            K = min(dt_update / self.tracking_time, 0.5)
            q = self.noise_floor * K * K / (1.0 - K)
            ratio = np.divide(q, prior_std**2, out=np.ones_like(q), where=prior_std > 0)
            self.decay = np.sqrt(np.clip(1.0 - ratio, 0.0, 1.0))       # (10,) a_j per update
        self._forward = _numpy_forward(model) if forward is None else forward
        self._output = model.output_from_features if output is None else output
        self.compiled = bool(compiled)
        if gain_lock not in GAIN_LOCKS:
            raise ValueError(f"gain_lock: expected one of {GAIN_LOCKS}, got {gain_lock!r}")
        self.gain_lock = gain_lock
        D = np.zeros((model.input_mean.size, 4))
        D[-4:] = np.diag(1.0 / model.input_std[-4:])
        self._lock_D = np.ascontiguousarray(D @ _LOCK_DIRECTIONS.get(gain_lock, np.zeros((4, 0))))
        self._hidden = (tuple(np.ascontiguousarray(w) for w in model.weights[:-1]),
                        tuple(np.ascontiguousarray(b) for b in model.biases[:-1]))
        self._lock_tiny = 1e-12 * float(self._P0.max())
        if adapt_outputs not in ADAPT_OUTPUTS:
            raise ValueError(f"adapt_outputs: expected one of {tuple(ADAPT_OUTPUTS)}, got {adapt_outputs!r}")
        self.adapt_outputs = adapt_outputs
        self._adapt_idx = np.array(ADAPT_OUTPUTS[adapt_outputs])
        self._monitor = self._make_monitor(adapt_window, adapt_false_alarm, adapt_baseline, dt_update)
        self.adapt_window = None if adapt_window is None else float(adapt_window)
        self.adapt_false_alarm, self.adapt_baseline = float(adapt_false_alarm), float(adapt_baseline)
        if adapt_inflate not in ADAPT_INFLATIONS:
            raise ValueError(f"adapt_inflate: expected one of {ADAPT_INFLATIONS}, got {adapt_inflate!r}")
        self.adapt_inflate = adapt_inflate
        if gain_trust is not None and not (math.isfinite(gain_trust) and gain_trust > 0):
            raise ValueError(f"gain_trust: expected a finite value > 0 (prior stds) or None, "
                             f"got {gain_trust!r}")
        self.gain_trust = None if gain_trust is None else float(gain_trust)
        self._trust_D = np.ascontiguousarray(D)                       # every input direction
        self._trust_bound = (np.zeros(W0.shape[0]) if gain_trust is None
                             else self.gain_trust * np.sqrt(self._P0[:, 0]))  # (10,) normalised
        self._guard = _make_guard(guard)
        self.reset()

    def _make_monitor(self, adapt_window, false_alarm, baseline, dt_update) -> InnovationMonitor | None:
        """The :class:`InnovationMonitor` of ``adapt_window`` [s] (None: off), checked."""
        if not (math.isfinite(baseline) and baseline > 0):
            raise ValueError(f"adapt_baseline: expected a finite value > 0 s, got {baseline!r}")
        if adapt_window is None:
            return None
        if not (math.isfinite(adapt_window) and adapt_window > 0):
            raise ValueError(f"adapt_window: expected a finite value > 0 s or None, got {adapt_window!r}")
        if not 0 < false_alarm < 1:
            raise ValueError(f"adapt_false_alarm: expected in (0, 1), got {false_alarm!r}")
        window = max(self.lag, int(round(adapt_window / dt_update)))
        return InnovationMonitor(self._adapt_idx.size, window, self.lag, false_alarm,
                                 max(window, int(round(baseline / dt_update))))

    def _lock_basis(self, x, u, D=None) -> np.ndarray:
        """``(H, k)`` orthonormal feature directions whose gain the lock keeps (:func:`gain_lock_basis`;
        ``D``: other input directions, default the lock's)."""
        m = self.model
        x_n = x if m.frame == "world" else state_in_heading_frame(np.ascontiguousarray(x, dtype=float))
        h = (network_input(x_n, u) - m.input_mean) / m.input_std
        return _lock_basis_compiled(h, self._lock_D if D is None else D, *self._hidden)

    def _gain_may_pass_bound(self, theta) -> bool:
        """Whether any output's weight drift ``|W_j - W0_j|`` exceeds its trust bound: a gain along a
        unit direction ``c`` drifts by ``|c . (W_j - W0_j)| <= |W_j - W0_j|``, so below every bound
        the trust region cannot act and its basis is not computed (per update, best of 7 rounds:
        69 us without the trust region, 85 us with it and this check, +40-60 us without the check)."""
        drift = theta[:, :-1] - self._theta0[:, :-1]
        return bool(np.any(np.einsum("jh,jh->j", drift, drift) > self._trust_bound ** 2))

    def reset(self) -> None:
        """Back to the prior (offline layer, ``P0``), counters zero."""
        self._theta = self._theta0.copy()
        self._P = np.stack([np.diag(p) for p in self._P0])
        self.innovations_clipped = 0
        self.extrapolated_updates = 0
        self.covariance_inflations = 0
        self.last_nis = None
        if self._monitor is not None:
            self._monitor.reset()
        self.gain_trust_updates = 0
        self.noise_variance = self.noise_floor.copy()
        self._r_est = self.noise_floor.copy()
        self.last_target = None
        self.last_prediction = None
        if self._guard is not None:
            self._guard.reset((self._theta, self._P))

    @property
    def counters(self) -> dict[str, int]:
        """:data:`LEARNER_COUNTERS` -> count since :meth:`reset`, ``extrapolated_updates`` included."""
        return {**super().counters, "extrapolated_updates": int(self.extrapolated_updates)}

    @property
    def prior_covariance(self) -> np.ndarray:
        """``P0 (10, H+1, H+1)``: the prior (and stationary) covariance of each output's ``[W_j, b_j]``."""
        return np.stack([np.diag(p) for p in self._P0])

    @property
    def covariance(self) -> np.ndarray:
        """``P (10, H+1, H+1)``: posterior covariance of each output's ``[W_j, b_j]`` (normalised units)."""
        return self._P.copy()

    def set_last_layer(self, W, b) -> None:
        """Replace the current mean (the fault ``learner_shock``); ``P`` and the guard's state stay."""
        W, b = np.array(W, float), np.array(b, float)
        if W.shape != self._theta[:, :-1].shape or b.shape != self._theta[:, -1].shape:
            raise ValueError(f"last layer: expected W {self._theta[:, :-1].shape} and b "
                             f"{self._theta[:, -1].shape}, got {W.shape} and {b.shape}")
        self._theta = np.concatenate([W, b[:, None]], axis=1)

    def noise_scale(self, phi) -> float:
        """Factor ``max(1, |phi|^2 / |phi_ref|^2) ^ extrapolation_power`` (>= 1) on the measurement
        noise of a transition with features ``phi (H,)``: the offline model's error is what
        :attr:`noise_floor` states near the training data's operating point; where the features
        grow beyond it (the network extrapolating) the target holds model error that no linear
        last layer explains, so the transition is trusted less (1 when ``extrapolation_power = 0``)."""
        if self.extrapolation_power == 0:
            return 1.0
        ratio = float(phi @ phi) / self._phi_ref_sq
        return ratio ** self.extrapolation_power if ratio > 1.0 else 1.0

    def epistemic_covariance(self, phi) -> np.ndarray:
        """Output covariance ``(10, 10)`` (diagonal, physical output units) at features ``phi (H,)``:
        ``phi~^T P_j phi~ output_std_j^2`` (outputs independent under the model)."""
        phi_t = np.append(np.asarray(phi, float), 1.0)
        var = np.einsum("h,jhg,g->j", phi_t, self._P, phi_t)
        return np.diag(var * self.model.output_std**2)

    @property
    def innovation_tests(self) -> int:
        """Output x window innovation tests since :meth:`reset` (0 when ``adapt_window`` is None)."""
        return 0 if self._monitor is None else self._monitor.tests

    @property
    def innovation_alarms(self) -> int:
        """Innovation tests that rejected since :meth:`reset` (each an output's window)."""
        return 0 if self._monitor is None else self._monitor.alarms

    def _adapt(self, theta, P, phi_t, target, r_used) -> None:
        """The innovation-adaptive step (``adapt_window``) on the predicted ``(theta, P)``, ``P``
        changed in place: this transition's NIS into the monitor, and at a rejected window the
        covariance of that output moved toward the prior (class docstring)."""
        Pphi = np.einsum("jhg,g->jh", P, phi_t)
        S = r_used + Pphi @ phi_t                               # (10,) predicted innovation variance
        nu = target - theta @ phi_t                             # before the clip
        self.last_nis = nu * nu / S
        verdict = self._monitor.add(self.last_nis[self._adapt_idx])
        if verdict is None:
            return
        alarm, ratios = verdict
        for j, ratio_j in zip(self._adapt_idx[alarm], ratios[alarm], strict=True):
            if self.adapt_inflate == "bias":
                gamma = bias_inflation(P[j], self._P0[j], S[j], ratio_j, self._lock_tiny)
                if gamma > 0:
                    P[j, -1, -1] += gamma
                    self.covariance_inflations += 1
                continue
            beta = inflation_toward_prior(P[j], self._P0[j], phi_t, S[j], ratio_j, self._lock_tiny)
            if beta > 0:
                P[j] *= 1.0 - beta
                P[j][np.diag_indices_from(P[j])] += beta * self._P0[j]
                self.covariance_inflations += 1

    def _predict(self, x_prev, u_prev, x_now) -> tuple[np.ndarray, float]:
        phi, pred = self._forward(x_prev, u_prev, self._theta[:, :-1], self._theta[:, -1])
        self.last_prediction = pred
        return phi, _transition_error_compiled(x_now, pred)

    def _update(self, x_prev, x_now, phi, u_prev) -> tuple[np.ndarray, np.ndarray]:
        """The filter's ``(theta, P)`` after one transition (new arrays; the raw update)."""
        theta, P = self._theta.copy(), self._P.copy()
        phi_t = np.append(phi, 1.0)
        m = self.model
        clip = -1.0 if self.innovation_clip is None else self.innovation_clip
        rho = self.noise_scale(phi)
        self.extrapolated_updates += rho > 1.0
        r_used = self.noise_variance * rho if rho > 1.0 else self.noise_variance
        if self.compiled:
            if np.any(self.decay < 1.0):
                _kalman_predict_compiled(theta, P, self._theta0, self._P0, self.decay)
            before = theta.copy() if self.gain_lock != "none" else theta
            x_prev_n, x_now_n = ((x_prev, x_now) if m.frame == "world" else
                                 transition_in_heading_frame(x_prev, x_now))
            target = _target_compiled(x_prev_n, x_now_n, theta @ phi_t, m.output_mean, m.output_std,
                                      m.residual)
            if self._monitor is not None:
                self._adapt(theta, P, phi_t, target, r_used)
            r_work = r_used.copy()
            self.innovations_clipped += _kalman_update_compiled(theta, P, phi_t, target, r_work,
                                                                clip, self._r_est, self.noise_floor * rho,
                                                                self._alpha)
            if self._alpha > 0:
                self.noise_variance = np.maximum(self.noise_floor, self._r_est)
        else:
            a = self.decay[:, None]
            theta = self._theta0 + a * (theta - self._theta0)
            P = (a * a)[:, :, None] * P + (1.0 - a * a)[:, :, None] * np.stack([np.diag(p) for p in self._P0])
            before = theta
            target = normalised_target(m, x_prev, x_now, theta @ phi_t)
            if self._monitor is not None:
                self._adapt(theta, P, phi_t, target, r_used)
            Pphi = P @ phi_t                                       # (10, n)
            nu = target - theta @ phi_t
            if self._alpha > 0:
                self._r_est += self._alpha * (nu**2 - Pphi @ phi_t - self._r_est)
                self.noise_variance = np.maximum(self.noise_floor, self._r_est)
                r_used = np.maximum(self.noise_floor * rho, self._r_est)  # as the compiled update
            S = r_used + Pphi @ phi_t                              # (10,)
            if clip > 0:
                lim = clip * np.sqrt(S)
                self.innovations_clipped += int(np.sum(np.abs(nu) > lim))
                nu = np.clip(nu, -lim, lim)
            theta = theta + Pphi * (nu / S)[:, None]
            P = P - Pphi[:, :, None] * Pphi[:, None, :] / S[:, None, None]
        if self.gain_lock != "none":
            _kalman_lock_compiled(theta, P, before, self._lock_basis(x_prev, u_prev), self._lock_tiny)
        if self.gain_trust is not None and self._gain_may_pass_bound(theta):
            basis = self._lock_basis(x_prev, u_prev, self._trust_D)
            self.gain_trust_updates += _kalman_gain_trust_compiled(theta, P, self._theta0, basis,
                                                                   self._trust_bound, self._lock_tiny) > 0
        self.last_target = target
        return theta, P

