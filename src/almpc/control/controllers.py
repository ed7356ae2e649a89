"""The controllers: the six of the paper's Tables II and III as named configurations, and the geometric one.

    controller = make_controller("adaptive", vehicle, ref, model=model)
    controller.reset(x0); command = controller.step(t, x_est, trusted=True)
    plant.step(command, augment=controller.augment)       # augment: the L1 hook or None
    controller.counters                                   # failures so far (CONTROLLER_COUNTERS)

=============  ==============  ==================  ===============  ==========
name           dynamics        uncertainty-aware   online learning  L1
=============  ==============  ==================  ===============  ==========
nominal        rigid body      no                  no               no
nominal_l1     rigid body      no                  no               yes
static         learned         no                  no               no
static_ua      learned         yes                 no               no
static_ol      learned         no                  yes              no
adaptive       learned         yes                 yes              no
=============  ==============  ==================  ===============  ==========

``geometric`` (the SE(3) tracking controller of :mod:`almpc.control.geometric`) flies the data
collection; :data:`PAPER_CONTROLLERS` are the six above.

One control step of :class:`ActiveLearningMPC` (paper, Fig. 2 and Sec. III-D):

1. *update* (OL): the learner sees ``(x_{t-k}, u_{t-k}, x_t)`` (``k`` = model step / control
   period) and updates the last layer; without OL the forward error is still computed (logged);
2. *uncertainty* (UA): the unscented transform propagates ``(x_t, Sigma_prior)`` through the
   network with the current last layer and the last applied input; ``Sigma_prior`` is the state
   estimator's covariance (see docs/active_learning.md); the weights follow
   :func:`almpc.control.weighting.uncertainty_weights`;
3. *MPC*: one SQP-RTI solve with those state weights and the current last layer (no rebuild).

Guard rails (``ActiveLearningOptions.guard_rails``, default on; docs/active_learning.md, "Guard
rails"): the learner screens every transition (:class:`almpc.learning.online.GuardRails`), a
transition that touches an estimate passed with ``trusted=False`` is not learned from, and the
solver refuses non-finite inputs with its own status and a finite fallback command. Every event is
counted in ``controller.counters`` (:data:`CONTROLLER_COUNTERS`).
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from types import MappingProxyType

import numpy as np

from almpc.control.mpc.controller import MPC_COUNTERS
from almpc.control.mpc.dynamics import INPUT_PRIORS
from almpc.control.weighting import UncertaintyWeighting, uncertainty_weights
from almpc.learning.online import (
    GAIN_LOCKS,
    LEARNER_COUNTERS,
    GuardRails,
    KalmanLastLayer,
    RLSLastLayer,
    SGDLastLayer,
    aligned_next_state,
    output_noise_std,
)
from almpc.models.mlp import DiscreteTimeMLP
from almpc.systems.commands import Command
from almpc.systems.state import NDX, NX, state_boxminus
from almpc.systems.vehicles import Vehicle
from almpc.uncertainty.compiled import FastModelUT
from almpc.uncertainty.epistemic import epistemic_tangent_covariance
from almpc.uncertainty.unscented import UnscentedTransform

CONTROLLER_COUNTERS = (*MPC_COUNTERS, *(f"learner_{key}" for key in LEARNER_COUNTERS))
"""Keys of ``controller.counters`` (dict[str, int], each cumulative since ``controller.reset``; every
key present from the start, 0 until its event happens). NominalMPC has the ``mpc_*`` and
``fallback_commands`` keys; the learned controllers have all of them (the ``learner_*`` ones stay 0
without online learning, where no transition is offered to the learner).

* ``mpc_success``: MPC solves whose every QP was solved (the plan flown);
* ``mpc_max_iterations``: iterated solves (max_iterations > 1) that did not meet the tolerance (plan flown);
* ``mpc_qp_max_iterations``: solves where HPIPM hit its iteration limit (its inexact plan flown);
* ``mpc_qp_failed``: solves whose QP HPIPM could not solve -> fallback command;
* ``mpc_nan_detected``: solves whose linearisation or QP step became non-finite -> fallback command;
* ``mpc_nonfinite_input``: solves refused before any QP: a NaN/inf in the estimate, the reference,
  the stage weights, the last layer or the model's weights -> fallback command;
* ``fallback_commands``: commands that are the solver's fallback, not a plan (the sum of the three
  failure kinds): per rotor the previous plan's input, else the reference input, else hover thrust;
  as rates, their collective thrust with the reference's body rates one interval ahead;
* ``learner_skipped_nonfinite``: transitions not learned from: NaN/inf in an estimate or input, or a
  model that predicts a non-finite state (NaN weights);
* ``learner_skipped_implausible``: transitions not learned from: a quaternion off unit norm by more
  than 0.1, or a forward error beyond the guard's bound (an outlier estimate);
* ``learner_skipped_untrusted``: transitions not learned from because one of their two estimates
  was passed with ``trusted=False`` (the loop's one-step prediction in place of a rejected estimate);
* ``learner_rejected_update``: learner updates discarded because the new last layer would be non-finite;
* ``learner_rolled_back``: times the last layer was reset to the last good layer because the
  learner's forward error diverged from the reference layer's (or to the offline layer: from its);
* ``learner_lr_lowered``: rollbacks after which the SGD learner steps at a lower rate (halved each
  time, down to 1/100 of ``lr``; GuardRails, "Rate after a rollback");
* ``learner_lr_capped``: SGD steps taken at the stability cap instead of the larger rate
  (GuardRails, "Stability cap");
* ``learner_extrapolated_updates``: Kalman updates whose features extrapolate beyond the training
  data's operating point (their noise scaled up, ``kalman_extrapolation_power``); an event, not a
  failure; 0 for SGD and RLS.

With ``guard_rails=False`` the ``learner_*`` counters stay 0 (the raw learner skips nothing) and
``trusted`` is ignored, except ``learner_extrapolated_updates`` (the rule is the filter's, not a
guard rail); the ``mpc_*`` counters still count.
"""

# Estimate noise of the simulator's default scenario (mocap level), used as the UT prior when no
# scenario is given: position [m], velocity [m/s], attitude [rad], body rates [rad/s].
DEFAULT_ESTIMATE_STD = (5e-4, 5e-3, 3e-3, 1e-2)
LEARNERS = ("sgd", "rls", "kalman")


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    name: str
    description: str
    learned: bool
    uncertainty_aware: bool = False
    online_learning: bool = False
    l1: bool = False


CONTROLLER_SPECS = MappingProxyType({s.name: s for s in (
    ControllerSpec("nominal", "MPC on the rigid-body model", learned=False),
    ControllerSpec("nominal_l1", "MPC on the rigid-body model + L1 adaptive augmentation", learned=False,
                   l1=True),
    ControllerSpec("static", "MPC on the offline-learned model", learned=True),
    ControllerSpec("static_ua", "Static + uncertainty-aware state weights", learned=True,
                   uncertainty_aware=True),
    ControllerSpec("static_ol", "Static + online last-layer learning", learned=True, online_learning=True),
    ControllerSpec("adaptive", "online learning + uncertainty awareness (the paper's method)", learned=True,
                   uncertainty_aware=True, online_learning=True),
    ControllerSpec("geometric", "SE(3) geometric tracking controller (rotor thrusts; data collection)",
                   learned=False),
)})
CONTROLLER_NAMES = tuple(CONTROLLER_SPECS)
# The six controllers of the paper's Tables II and III (every experiment flies these).
PAPER_CONTROLLERS = CONTROLLER_NAMES[:6]


@dataclasses.dataclass(frozen=True)
class ActiveLearningOptions:
    """Options of the learned-model controllers (defaults: the paper's).

    Attributes:
        N, horizon: MPC shooting steps and horizon [s].
        command: "rates" (collective thrust + body rates to the onboard rate loop, the paper's
            interface, Sec. IV) or "thrusts" (rotor thrusts). With the shipped 50 ms model,
            "thrusts" made Static crash on the default circle (6.2 s) while "rates" flew it at
            6.5 cm (docs/active_learning.md): the rate loop absorbs the model's rotational error.
        learner: "kalman" (default; Kalman filter on the last layer with a mean-reverting random
            walk, beyond the paper, KalmanLastLayer: it meets more of the online-learning goals than
            the paper's SGD, docs/active_learning.md), "sgd" (the paper's; ``almpc experiment``
            flies it by default, to reproduce the paper) or "rls" (recursive least squares).
        batch_size, lr: SGD buffer ``B`` and learning rate.
        prior_weight, max_step: SGD safeguards beyond the paper, off by default: L2 pull toward the
            offline last layer and a trust region on one update (see SGDLastLayer).
        gain_lock: SGD safeguard beyond the paper, "none" by default: "collective" / "all" keep the
            model's input gain at each transition (SGDLastLayer; the mass-growth crash).
        forgetting, prior_variance, noise_variance: RLS options (see RLSLastLayer).
        kalman_noise_std: Kalman measurement noise, ``(v [m/s], attitude [rad], w [rad/s])`` one-step
            RMSEs (learning.online.output_noise_std); None: the model file's offline validation
            one-step RMSEs (flight.build fills them in), else the estimate noise of ``estimate_std``
            over one transition (``sqrt 2`` times each block's std).
        kalman_tracking_time: [s] the Kalman bias's steady-state time constant; None: ``horizon``.
        kalman_memory, kalman_prior_std, kalman_weight_fraction, kalman_clip, kalman_noise_window,
        kalman_extrapolation_power, kalman_adapt_window, kalman_adapt_false_alarm, kalman_adapt_inflate,
        kalman_adapt_outputs:
            Kalman options ``memory`` [s] (None: from the tracking time), ``prior_std`` [normalised],
            ``weight_fraction``, ``innovation_clip`` [std], ``noise_window`` [s],
            ``extrapolation_power``, ``adapt_window`` [s] (None: off; the innovation-adaptive
            covariance), ``adapt_false_alarm``, ``adapt_inflate`` and ``adapt_outputs`` (KalmanLastLayer;
            defaults and their rules there).
        kalman_gain_lock, kalman_gain_trust: KalmanLastLayer's ``gain_lock`` ("none" default) and
            ``gain_trust``, default 3: the learned input gains stay within 3 prior stds of the offline
            model's at each transition (the innovation clip's 3 std; None: off). It removes the
            rotor_loss crash and changes no ordinary flight by more than it improves mass growth
            (docs/active_learning.md, "Input gains: lock or trust region").
        alpha, kappa, beta: unscented-transform parameters.
        estimate_std: UT prior std per block (p [m], v [m/s], theta [rad], w [rad/s]).
        max_ratio: clip of each uncertainty-aware weight relative to its base.
        epistemic: add the learner's posterior (epistemic) covariance of the last layer, carried
            through the model at every sigma point of the UT (almpc.uncertainty.epistemic), to the
            UT covariance of the estimator's prior before the weights are computed; needs a learner
            with ``epistemic_covariance(phi)`` (``rls``; not ``sgd``).
        ua_relative: weights follow the predicted variances relative to the prior's (True) or the
            paper's raw inverse variances (False); see almpc.control.weighting.
        input_delay_steps: control periods between sending a command and its effect showing in the
            estimate (command delay + estimate delay); the learner pairs each observed transition
            with the input that actually drove it (``u_{t-k-d}``), not the last one sent.
        diagnostics: also report per-step diagnosis data (forward error per tangent component,
            last-layer change, QP iterations, MPC status, planned next state); off in benchmarks.
        measured_input: pair transitions with the thrusts measured at the motors when the runner
            reports them (``observe_applied_input``), else with the MPC's sent input shifted by
            ``input_delay_steps``.
        compiled: run the UT and the one-point forward passes compiled (almpc.uncertainty.compiled);
            False: the numpy reference (same results to round-off, ~10x slower).
        fixed_state_weights: None (the config's Q_x, the paper's) or 13 diagonal state weights
            ``[p (3), v (3), q_wxyz (4), w (3)]`` (>= 0, finite) used as Q_x on every stage instead;
            for controllers without uncertainty awareness (static, static_ol). The Table V control
            run: Static with the time-mean of Static+UA's weights (experiments.paper.run_ua_ablation).
        guard_rails: the learner's guard rails (beyond the paper, default on): skip non-finite,
            implausible and untrusted transitions, reject non-finite updates, roll back a diverging
            layer (almpc.learning.online.GuardRails, defaults). False: the paper's raw learner,
            bit-identical to the code before guard rails (tested), and ``step``'s ``trusted`` is
            ignored. The solver's non-finite-input check is always on (it changes nothing finite).
        input_prior: the MPC's input path (beyond the paper): "rigid_body" plans with
            almpc.control.mpc.InputPriorDynamics (the network sees the collective thrust within its
            training band, the rigid body gives the torques and the thrust beyond the band), "none"
            the network alone, "auto" (default) "rigid_body" for a model trained on real logs
            through an input map (``model.input_map``: the shipped Crazyflie model), else "none"
            (the paper250 models). docs/models.md, "The input path of a model trained on real logs".
        learn_planned_model: with the input prior, the online learner (and Static's forward error)
            learns the model the MPC plans with (default True): the network at the clipped
            collective thrust, against the next state less the rigid body's part
            (``InputPriorDynamics.network_transition``). False: the network with the applied
            thrusts, whose input path the plan does not use (the code before the option; the
            flights that chose the default: docs/models.md, "What the online learner learns with
            the prior"). Without the prior: no effect.
    """

    N: int = 20
    horizon: float = 1.0
    command: str = "rates"
    learner: str = "kalman"
    batch_size: int = 20
    lr: float = 2e-4
    prior_weight: float = 0.0
    max_step: float | None = None
    forgetting: float = 0.999
    prior_variance: float = 1e-2
    noise_variance: float = 1e-2
    kalman_noise_std: tuple | None = None
    kalman_memory: float | None = None
    kalman_tracking_time: float | None = None
    kalman_prior_std: float = 1.0
    kalman_weight_fraction: float = 0.01
    kalman_noise_window: float | None = None
    kalman_gain_lock: str = "none"
    kalman_gain_trust: float | None = 3.0
    kalman_clip: float | None = 3.0
    kalman_extrapolation_power: float = 2.0
    kalman_adapt_window: float | None = None
    kalman_adapt_false_alarm: float = 1e-4
    kalman_adapt_inflate: str = "prior"
    kalman_adapt_outputs: str = "all"
    alpha: float = 1e-3
    kappa: float = 1.0
    beta: float = 2.0
    estimate_std: tuple = DEFAULT_ESTIMATE_STD
    max_ratio: float = 10.0
    epistemic: bool = False
    ua_relative: bool = True
    input_delay_steps: int = 0
    diagnostics: bool = True
    compiled: bool = True
    measured_input: bool = True
    fixed_state_weights: tuple | None = None
    gain_lock: str = "none"
    guard_rails: bool = True
    input_prior: str = "auto"
    learn_planned_model: bool = True

    def __post_init__(self):
        for name in ("guard_rails", "learn_planned_model"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"{name}: expected true or false, got {getattr(self, name)!r}")
        if self.fixed_state_weights is not None:
            w = np.asarray(self.fixed_state_weights, float)
            if w.shape != (NX,) or not np.all(np.isfinite(w)) or not np.all(w >= 0):
                raise ValueError(f"fixed_state_weights: expected None or {NX} finite weights >= 0 "
                                 f"[p, v, q_wxyz, w], got {self.fixed_state_weights}")
            object.__setattr__(self, "fixed_state_weights", tuple(float(v) for v in w))  # hashable
        if self.learner not in LEARNERS:
            raise ValueError(f"learner: expected one of {LEARNERS}, got {self.learner!r}")
        # SGD's, checked whatever the learner: a bad value is an error even where it is not used
        if not _finite_positive(self.lr):
            raise ValueError(f"lr: expected a finite number > 0, got {self.lr!r}")
        if isinstance(self.batch_size, bool) or not isinstance(self.batch_size, int | np.integer) \
                or self.batch_size < 1:
            raise ValueError(f"batch_size: expected an integer >= 1, got {self.batch_size!r}")
        if self.epistemic and self.learner == "sgd":
            raise ValueError("epistemic: needs a learner with a posterior covariance, learner='kalman' or "
                             "'rls' (SGD has none)")
        if self.kalman_noise_std is not None:
            noise = np.asarray(self.kalman_noise_std, float)
            if noise.shape != (3,) or not np.all(np.isfinite(noise) & (noise > 0)):
                raise ValueError(f"kalman_noise_std: expected None or 3 finite values > 0 (v [m/s], "
                                 f"attitude [rad], w [rad/s]), got {self.kalman_noise_std}")
            object.__setattr__(self, "kalman_noise_std", tuple(float(v) for v in noise))
        _check_kalman_options(self)
        if self.input_prior not in ("auto", *INPUT_PRIORS):
            raise ValueError(f"input_prior: expected 'auto' or one of {INPUT_PRIORS}, "
                             f"got {self.input_prior!r}")
        if self.gain_lock not in GAIN_LOCKS or (self.gain_lock != "none" and self.learner != "sgd"):
            raise ValueError(f"gain_lock: expected one of {GAIN_LOCKS}, and 'none' unless learner='sgd'; "
                             f"got {self.gain_lock!r} with learner={self.learner!r}")
        if int(self.input_delay_steps) != self.input_delay_steps or self.input_delay_steps < 0:
            raise ValueError(f"input_delay_steps: expected an integer >= 0, got {self.input_delay_steps}")
        std = np.asarray(self.estimate_std, float)
        if std.shape != (4,) or not np.all(std > 0):
            raise ValueError(f"estimate_std: expected 4 positive stds (p, v, theta, w), "
                             f"got {self.estimate_std}")

    @property
    def prior_covariance(self) -> np.ndarray:
        """``(12, 12)`` diagonal tangent covariance of the state estimate."""
        return np.diag(np.repeat(np.asarray(self.estimate_std, float) ** 2, 3))

    def replace(self, **changes) -> ActiveLearningOptions:
        return dataclasses.replace(self, **changes)


def resolve_input_prior(input_prior: str, model) -> str:
    """``"none"`` or ``"rigid_body"`` for ``ActiveLearningOptions.input_prior`` and ``model``: "auto" is
    "rigid_body" for a model trained through an input map (real PWM logs), else "none"."""
    if input_prior != "auto":
        return input_prior
    return "none" if getattr(model, "input_map", None) is None else "rigid_body"


def planning_dynamics(model, vehicle: Vehicle, input_prior: str = "auto"):
    """The MPC's dynamics of a learned controller: ``LearnedDynamics(model)``, wrapped in
    ``InputPriorDynamics`` where ``input_prior`` resolves to "rigid_body" (:func:`resolve_input_prior`)."""
    from almpc.control.mpc import InputPriorDynamics, LearnedDynamics

    dynamics = LearnedDynamics(model)
    if resolve_input_prior(input_prior, model) == "rigid_body":
        dynamics = InputPriorDynamics(dynamics, vehicle)
    return dynamics


def _shifted(prediction: np.ndarray | None, offset: np.ndarray | None) -> np.ndarray | None:
    """The network's one-step prediction ``(13,)`` plus the rigid body's part (None: none)."""
    return prediction if prediction is None or offset is None else prediction + offset


def _positive(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and value > 0


def _finite_positive(value) -> bool:
    return _positive(value) and bool(np.isfinite(value))


def _check_kalman_options(opt: ActiveLearningOptions) -> None:
    """The Kalman learner's options, each named in its error (ValueError)."""
    checks = (
        ("kalman_memory", opt.kalman_memory is None or _positive(opt.kalman_memory), "> 0 s, inf or None"),
        ("kalman_tracking_time",
         opt.kalman_tracking_time is None or _finite_positive(opt.kalman_tracking_time),
         "finite > 0 s or None"),
        ("kalman_prior_std", _finite_positive(opt.kalman_prior_std), "finite > 0"),
        ("kalman_weight_fraction", isinstance(opt.kalman_weight_fraction, int | float)
         and 0 <= opt.kalman_weight_fraction <= 1, "in [0, 1]"),
        ("kalman_clip", opt.kalman_clip is None or _positive(opt.kalman_clip), "> 0 or None"),
        ("kalman_extrapolation_power", _finite_positive(opt.kalman_extrapolation_power)
         or opt.kalman_extrapolation_power == 0, "finite >= 0"),
        ("kalman_noise_window", opt.kalman_noise_window is None or _positive(opt.kalman_noise_window),
         "> 0 s or None"),
        ("kalman_gain_lock", opt.kalman_gain_lock in GAIN_LOCKS, f"one of {GAIN_LOCKS}"),
        ("kalman_adapt_window", opt.kalman_adapt_window is None or _finite_positive(opt.kalman_adapt_window),
         "finite > 0 s or None"),
        ("kalman_adapt_false_alarm", _positive(opt.kalman_adapt_false_alarm)
         and opt.kalman_adapt_false_alarm < 1, "in (0, 1)"),
        ("kalman_adapt_inflate", opt.kalman_adapt_inflate in ("prior", "bias"), "'prior' or 'bias'"),
        ("kalman_adapt_outputs", opt.kalman_adapt_outputs in ("all", "v_w"), "'all' or 'v_w'"),
        ("kalman_gain_trust", opt.kalman_gain_trust is None or _finite_positive(opt.kalman_gain_trust),
         "finite > 0 (prior stds) or None"),
    )
    for name, ok, expected in checks:
        if not ok:
            raise ValueError(f"{name}: expected {expected}, got {getattr(opt, name)!r}")


def kalman_noise_of(options: ActiveLearningOptions) -> tuple[float, float, float]:
    """``(v [m/s], attitude [rad], w [rad/s])`` noise of the Kalman learner's measurements:
    ``options.kalman_noise_std``, or without it the estimate noise over one transition (each of the
    two estimates of a transition carries ``estimate_std``'s noise: ``sqrt 2`` times that std)."""
    if options.kalman_noise_std is not None:
        return options.kalman_noise_std
    _, v, theta, w = (np.sqrt(2.0) * np.asarray(options.estimate_std, float)).tolist()
    return v, theta, w


class GridReference:
    """``ref`` as ``times -> (x_des (M, 13), u_des (M, 4))``, planned once per time on a grid.

    The MPC asks every control period for ``t + i * interval``; with ``t`` and ``interval`` whole
    multiples of ``grid`` (10 ms control, 50 ms intervals) consecutive requests share 20 of their 21
    times, so the flatness planner (about 0.3 ms for 21 points) runs once per ``block`` grid points
    instead of once per step. Times off the grid are planned directly (same values, no cache).
    """

    def __init__(self, vehicle: Vehicle, ref, grid: float, block: int = 256):
        from almpc.trajectories.flatness import FlatnessPlanner

        if not grid > 0 or block < 1:
            raise ValueError(f"GridReference: expected grid > 0 and block >= 1, got {grid}, {block}")
        self._planner, self._ref = FlatnessPlanner(vehicle), ref
        self.grid, self.block = float(grid), int(block)
        self._start = 0
        self._X = np.zeros((0, NX))
        self._U = np.zeros((0, 4))

    def _plan(self, times) -> tuple[np.ndarray, np.ndarray]:
        x, u = self._planner.plan(self._ref, np.asarray(times, float))
        return np.asarray(x, float), np.asarray(u, float)

    def __call__(self, times) -> tuple[np.ndarray, np.ndarray]:
        times = np.asarray(times, float)
        index = np.rint(times / self.grid)
        if np.max(np.abs(times - index * self.grid)) > 1e-9:
            return self._plan(times)
        index = index.astype(np.int64)
        lo, hi = int(index.min()), int(index.max())
        if lo < self._start or hi >= self._start + len(self._X):
            self._start = lo
            self._X, self._U = self._plan(self.grid * np.arange(lo, max(hi + 1, lo + self.block)))
        k = index - self._start
        return self._X[k], self._U[k]


def estimate_std_of(scenario) -> tuple:
    """The UT prior of a simulator scenario: its estimate-noise stds (floored at 1e-6)."""
    stds = (scenario.position_noise, scenario.velocity_noise, scenario.attitude_noise, scenario.rate_noise)
    return tuple(max(float(s), 1e-6) for s in stds)


def _fixed_weight_fields(options: ActiveLearningOptions, uncertainty_aware: bool) -> dict:
    """MPCConfig Q_x fields for ``options.fixed_state_weights`` (``{}`` when None)."""
    if options.fixed_state_weights is None:
        return {}
    if uncertainty_aware:
        raise ValueError("fixed_state_weights: only for controllers without uncertainty awareness "
                         "(static, static_ol); the UA weights replace Q_x every step")
    w = np.asarray(options.fixed_state_weights, float)
    return {"p_weights": w[0:3], "v_weights": w[3:6], "q_weights": w[6:10], "w_weights": w[10:13]}


class ActiveLearningMPC:
    """MPC whose learned model adapts online and whose state weights follow the model's uncertainty.

    Args:
        vehicle: the vehicle (planner, bounds).
        ref: reference (``ref.flat(t)``).
        model: the offline model (``model.dt`` a whole multiple of the control period).
        uncertainty_aware, online_learning: the two switches of Table II.
        options: :class:`ActiveLearningOptions`.
        control_dt: control period [s] of the loop that calls :meth:`step`.
        name: label used in logs.
    """

    augment = None

    def __init__(self, vehicle: Vehicle, ref, model: DiscreteTimeMLP, *, uncertainty_aware: bool,
                 online_learning: bool, options: ActiveLearningOptions | None = None,
                 control_dt: float = 0.01, name: str = ""):
        from almpc.control.mpc import MPCConfig, MPCController, MPCSolver

        self.options = ActiveLearningOptions() if options is None else options
        ratio = model.dt / control_dt
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"model.dt: expected a whole multiple of control_dt {control_dt} s, "
                             f"got {model.dt} s")
        self.model, self.vehicle, self.name = model, vehicle, name
        self.uncertainty_aware, self.online_learning = uncertainty_aware, online_learning
        self._lag = int(round(ratio))
        opt = self.options
        self.config = MPCConfig.for_vehicle(vehicle, N=opt.N, horizon=opt.horizon,
                                            **_fixed_weight_fields(opt, uncertainty_aware))
        self.input_prior = resolve_input_prior(opt.input_prior, model)
        dynamics = planning_dynamics(model, vehicle, self.input_prior)
        self.solver = MPCSolver(self.config, dynamics)
        # the planned network's view of each observed transition, or None: the network as it is
        self._network_transition = (dynamics.network_transition
                                    if opt.learn_planned_model and self.input_prior == "rigid_body" else None)
        self.ut = UnscentedTransform(opt.alpha, opt.kappa, opt.beta)
        # compiled UT and one-point forward pass (same results as the numpy reference to round-off)
        self.fast = FastModelUT(model, self.ut) if opt.compiled else None
        forward = None if self.fast is None else self.fast.features_and_step
        output = None if self.fast is None else self.fast.step_from_features
        guard = GuardRails() if opt.guard_rails else None
        if opt.learner == "sgd":
            self.learner = SGDLastLayer(model, batch_size=opt.batch_size, lr=opt.lr,
                                        prior_weight=opt.prior_weight, max_step=opt.max_step, forward=forward,
                                        compiled=opt.compiled, gain_lock=opt.gain_lock, guard=guard,
                                        output=output)
        elif opt.learner == "rls":
            self.learner = RLSLastLayer(model, forgetting=opt.forgetting, prior_variance=opt.prior_variance,
                                        noise_variance=opt.noise_variance, guard=guard)
        else:
            self.learner = KalmanLastLayer(model, noise_std=output_noise_std(*kalman_noise_of(opt)),
                                           lag=self._lag, memory=opt.kalman_memory,
                                           tracking_time=(opt.horizon if opt.kalman_tracking_time is None
                                                          else opt.kalman_tracking_time),
                                           prior_std=opt.kalman_prior_std,
                                           weight_fraction=opt.kalman_weight_fraction,
                                           innovation_clip=opt.kalman_clip,
                                           noise_window=opt.kalman_noise_window,
                                           gain_lock=opt.kalman_gain_lock, gain_trust=opt.kalman_gain_trust,
                                           extrapolation_power=opt.kalman_extrapolation_power,
                                           adapt_window=opt.kalman_adapt_window,
                                           adapt_false_alarm=opt.kalman_adapt_false_alarm,
                                           adapt_inflate=opt.kalman_adapt_inflate,
                                           adapt_outputs=opt.kalman_adapt_outputs,
                                           forward=forward, output=output, compiled=opt.compiled,
                                           guard=guard)
        if opt.epistemic and not callable(getattr(self.learner, "epistemic_covariance", None)):
            raise ValueError(f"epistemic: the learner {opt.learner!r} has no epistemic_covariance(phi)")
        self._prior = opt.prior_covariance
        self._sigma_deltas = self.ut.sigma_deltas(self._prior)  # fixed prior: factorised once
        self._base_weights = self.config.stage_state_weights
        base = self._base_weights[0]
        # stage weights scale by w / base; components with base 0 keep their (terminal) weights
        self._inv_base = np.divide(1.0, base, out=np.zeros(NX), where=base > 0)
        self._unweighted = (base <= 0).astype(float)
        self._weighting = UncertaintyWeighting(base, max_ratio=opt.max_ratio,
                                               reference_Sigma=self._prior if opt.ua_relative else None)
        self._weights = self._base_weights
        self.reference = GridReference(vehicle, ref, control_dt)
        self.inner = MPCController(self.solver, vehicle, self.reference, command=opt.command,
                                   weights=lambda *args: self._weights, last_layer=lambda: self._last_layer)
        self.reset(None)

    def reset(self, x0) -> None:
        self.learner.reset()
        self.inner.reset(x0)
        self._last_layer = self.model.last_layer
        self._weights = self._base_weights
        # (x_est, u_sent, trusted) of the last k + d steps: x_{t-k} and the input u_{t-k-d} that drove it
        self._history: deque = deque(maxlen=self._lag + self.options.input_delay_steps)
        # thrusts measured at the motors after each plant step (observe_applied_input), newest last
        self._applied: deque = deque(maxlen=self._lag)
        self._measured = False
        self.diagnostics: dict = {}

    @property
    def counters(self) -> dict[str, int]:
        """:data:`CONTROLLER_COUNTERS` -> count since :meth:`reset` (a new dict each call, ~1 us)."""
        out = self.inner.counters
        for key, value in self.learner.counters.items():
            out["learner_" + key] = value
        return out

    def _update(self, x_est, trusted: bool) -> tuple[float, np.ndarray | None, float, float]:
        """Online step; returns (forward error, one-step prediction of ``x_est`` (13,) or None,
        prediction seconds, update seconds)."""
        if self._measured and len(self._applied) == self._lag and len(self._history) >= self._lag:
            # the training data's pairing: the estimate of step t-k with the thrusts sent to the
            # motors during step t-k (whatever the command interface and its delay)
            x_old, u_old = self._history[-self._lag][0], self._applied[0]
        elif not self._measured and len(self._history) == self._history.maxlen:
            x_old, u_old = self._history[-self._lag][0], self._history[0][1]
        else:
            return float("nan"), None, 0.0, 0.0
        # the transition touches an untrusted estimate at either end: not learned from (guard rails)
        trusted = trusted and self._history[-self._lag][2]
        t0 = time.perf_counter()
        target, offset = x_est, None
        if self._network_transition is not None:
            u_old, target = self._network_transition(x_old, u_old, x_est)
            offset = x_est - target  # the rigid body's part, added back to the network's prediction
        if self.options.guard_rails and self.online_learning:
            err = self.learner.observe(x_old, u_old, target, trusted=trusted)
            self._last_layer = self.learner.last_layer
            return err, _shifted(self.learner.last_prediction, offset), 0.0, time.perf_counter() - t0
        if self.options.guard_rails and not trusted:  # (Static: no forward error against a prediction)
            return float("nan"), None, 0.0, 0.0
        if not self.online_learning:
            W, b = self._last_layer
            pred = (self.model.step(x_old, u_old, W, b) if self.fast is None else
                    self.fast.features_and_step(x_old, u_old, W, b)[1])
            err = float(np.sum((aligned_next_state(target, pred) - pred) ** 2))
            return err, _shifted(pred, offset), time.perf_counter() - t0, 0.0
        err = self.learner.observe(x_old, u_old, target)
        self._last_layer = self.learner.last_layer
        return err, _shifted(self.learner.last_prediction, offset), 0.0, time.perf_counter() - t0

    def _uncertainty(self, x_est, u) -> tuple[np.ndarray, np.ndarray]:
        """UT covariance ``(12, 12)`` of the one-step prediction (with ``epistemic``: plus the
        learner's posterior carried through the model at the sigma points) and the stage weights
        ``(N+1, 13)``."""
        W, b = self._last_layer
        if self.fast is not None:
            mean, Sigma = self.fast.propagate(x_est, u, W, b, self._sigma_deltas)
        else:
            points = self.ut.sigma_points_from_deltas(x_est, self._sigma_deltas)
            U = np.broadcast_to(u, (self.ut.num_points, 4))
            mean, Sigma = self.ut.mean_and_covariance(self.model.step(points, U, W, b))
        if self.options.epistemic:  # a zero posterior adds exactly 0: the aleatoric-only weights
            points = self.ut.sigma_points_from_deltas(x_est, self._sigma_deltas)
            Sigma = Sigma + epistemic_tangent_covariance(self.model, points, u, W, b, self.ut.weights_mean,
                                                         self.learner.epistemic_covariance, fast=self.fast)
        if self.options.compiled:
            w = self._weighting(Sigma)
        else:
            reference = self._prior if self.options.ua_relative else None
            w = uncertainty_weights(self._base_weights[0], Sigma, max_ratio=self.options.max_ratio,
                                    reference_Sigma=reference)
        return Sigma, self._base_weights * (w * self._inv_base + self._unweighted)

    def step(self, t: float, x_est, *, trusted: bool = True) -> Command:
        """One control step from the estimate ``x_est (13,)`` at ``t`` [s].

        ``trusted=False``: ``x_est`` is not a measurement (the loop replaced a rejected estimate by
        a one-step prediction); the MPC flies from it, the learner uses no transition that touches
        it (counted as ``learner_skipped_untrusted``). Ignored with ``guard_rails=False``.
        """
        t_start = time.perf_counter()
        x_est = np.asarray(x_est, float)
        err, pred, t_pred, t_update = self._update(x_est, bool(trusted))
        t0 = time.perf_counter()
        Sigma = np.full((NDX, NDX), np.nan)
        if self.uncertainty_aware:
            u_last = (self._applied[-1] if self._measured and self._applied else
                      self._history[-1][1] if self._history else self.inner.references(t)[1][0])
            Sigma, self._weights = self._uncertainty(x_est, u_last)
        t_ut = time.perf_counter() - t0
        t0 = time.perf_counter()
        command = self.inner.step(t, x_est)
        t_mpc = time.perf_counter() - t0
        res = self.inner.diagnostics["result"]
        self._history.append((x_est.copy(), res.u0.copy(), bool(trusted)))
        self.diagnostics = {
            **self.inner.diagnostics, "u0": res.u0, "forward_error": err, "Sigma": Sigma,
            "state_weights": self._weights[0].copy(),
            "timings": {"prediction": t_pred, "update": t_update, "unscented": t_ut, "mpc": t_mpc,
                        "total": time.perf_counter() - t_start},
            **(self._extra_diagnostics(x_est, pred, res) if self.options.diagnostics else {}),
        }
        return command

    def observe_applied_input(self, thrusts) -> None:
        """The rotor thrusts ``(4,)`` [N] sent to the motors during the last plant step (the
        runner calls this after every step when the plant reports them; cf. the paper's recorded
        motor speeds). From then on the learner and the UT use these instead of the MPC's plan:
        under the ``rates`` interface the onboard rate loop, not the MPC, sets the differential
        thrusts, and the offline data paired each estimate with these thrusts too."""
        thrusts = np.asarray(thrusts, float)
        if thrusts.shape != (4,) or not np.all(np.isfinite(thrusts)):
            raise ValueError(f"thrusts: expected 4 finite values [N], got {thrusts}")
        if self.options.measured_input:
            self._measured = True
            self._applied.append(thrusts.copy())

    def _extra_diagnostics(self, x_est, pred, res) -> dict:
        """Per-step quantities the runner logs for diagnosis (see closed_loop.EXTRA_WIDTHS)."""
        W, b = self._last_layer
        W0, b0 = self.model.last_layer
        delta = float(np.sqrt(np.sum((W - W0) ** 2) + np.sum((b - b0) ** 2)))
        fe = np.full(NDX, np.nan) if pred is None else state_boxminus(x_est, pred)
        return {"forward_error_tangent": fe, "last_layer_change": delta,
                "qp_iterations": float(res.qp_iterations), "mpc_ok": float(res.status.ok),
                "x_plan_next": np.asarray(res.X[1], float)}


class NominalMPC:
    """MPC on the rigid-body model (paper's Nominal), optionally with the L1 augmentation.

    With ``l1``, ``augment`` is an :class:`~almpc.control.l1.L1Augmentation` for ``plant.step``:
    the plant runs it at its inner-loop rate on a noisy, delayed measured state (what an onboard
    loop has), not on the true state; :meth:`reset` starts its predictor at the estimate ``x0``.
    """

    def __init__(self, vehicle: Vehicle, ref, *, l1: bool = False,
                 options: ActiveLearningOptions | None = None, name: str = "", control_dt: float = 0.01):
        from almpc.control.mpc import MPCConfig, MPCController, MPCSolver, NominalDynamics

        opt = ActiveLearningOptions() if options is None else options
        self.vehicle, self.name, self.options = vehicle, name, opt
        self.config = MPCConfig.for_vehicle(vehicle, N=opt.N, horizon=opt.horizon)
        self.solver = MPCSolver(self.config, NominalDynamics(vehicle))
        self.reference = GridReference(vehicle, ref, control_dt)
        self.inner = MPCController(self.solver, vehicle, self.reference, command=opt.command)
        self.augment = None
        if l1:
            from almpc.control.l1 import L1Augmentation, L1Config

            self.augment = L1Augmentation(vehicle, L1Config())
        self.diagnostics: dict = {}

    def reset(self, x0) -> None:
        self.inner.reset(x0)
        if self.augment is not None and x0 is not None:
            self.augment.reset(np.asarray(x0, float))
        self.diagnostics = {}

    @property
    def counters(self) -> dict[str, int]:
        """The MPC keys of :data:`CONTROLLER_COUNTERS` -> count since :meth:`reset`."""
        return self.inner.counters

    def step(self, t: float, x_est, *, trusted: bool = True) -> Command:
        """One control step; ``trusted`` is accepted for the loop's uniform call and ignored (nothing
        here learns from the estimate)."""
        t0 = time.perf_counter()
        command = self.inner.step(t, np.asarray(x_est, float))
        elapsed = time.perf_counter() - t0
        res = self.inner.diagnostics["result"]
        self.diagnostics = {
            **self.inner.diagnostics, "u0": res.u0, "forward_error": float("nan"),
            "Sigma": np.full((NDX, NDX), np.nan), "state_weights": self.config.state_weights,
            "timings": {"prediction": 0.0, "update": 0.0, "unscented": 0.0, "mpc": elapsed, "total": elapsed},
            "qp_iterations": float(res.qp_iterations), "mpc_ok": float(res.status.ok),
            "x_plan_next": np.asarray(res.X[1], float),
        }
        return command


def make_controller(name: str, vehicle: Vehicle, ref, *, model: DiscreteTimeMLP | None = None,
                    options: ActiveLearningOptions | None = None, control_dt: float = 0.01):
    """One of :data:`CONTROLLER_NAMES`; the learned ones need ``model``."""
    spec = CONTROLLER_SPECS.get(name)
    if spec is None:
        raise ValueError(f"controller: expected one of {CONTROLLER_NAMES}, got {name!r}")
    if name == "geometric":
        from almpc.control.geometric import GeometricController

        return GeometricController(vehicle, ref, control_dt=control_dt)
    if not spec.learned:
        return NominalMPC(vehicle, ref, l1=spec.l1, options=options, name=name, control_dt=control_dt)
    if model is None:
        raise ValueError(f"model: controller {name!r} needs a learned model (DiscreteTimeMLP)")
    return ActiveLearningMPC(vehicle, ref, model, uncertainty_aware=spec.uncertainty_aware,
                             online_learning=spec.online_learning, options=options, control_dt=control_dt,
                             name=name)
