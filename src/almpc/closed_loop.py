"""The one closed-loop stepping loop: what a control step is, in one place.

Both public runners are thin adapters onto :func:`fly_steps` and differ only in what they record
and in the parameters below:

- :func:`almpc.sim_runner.run_closed_loop` (``almpc sim``, ``collect``, ``demo``,
  :mod:`almpc.evaluation.sim_test_flights`): rows of a :class:`~almpc.sim_runner.SimLog`, written
  after the plant step (with that step's ``plant.info``); stops on ground contact only.
- :func:`almpc.experiments.closed_loop.run` (``almpc fly``, ``experiment``): a
  :class:`~almpc.experiments.closed_loop.FlightResult`, written before the plant step (the
  controller's diagnostics of the step, ``plant.info`` of the previous one); stops on any crash
  of :class:`CrashLimits`.

One control step ``k`` (``t = plant.time`` [s], the start of the step)::

    x_true = plant.true_state                          (13,) true state at t
    command = controller.step(t, x_est)                x_est: the estimate at t (13,)
    on_command(step)                                   sink, before the plant moves
    x_est = plant.step(command, augment=augment)       augment: e.g. the controller's L1 hook
    controller.observe_applied_input(u)                u = plant.info["commanded_thrusts"] (4,) [N],
                                                       if report_applied_input and the method exists
    on_step(step)                                      sink, after the plant moved
    reason = stop(k, t)                                "": go on; else the run ends after this step
    progress(k, steps)                                 only after steps that did not end the run

An exception in the controller, the plant or a sink propagates; the sinks have seen every step
before it (the runners keep their logs in a ``finally``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from almpc.systems.state import P


class _ControllerAugment:
    def __repr__(self) -> str:
        return "CONTROLLER_AUGMENT"


# marks "use the controller's own ``augment`` attribute (or None)"
CONTROLLER_AUGMENT = _ControllerAugment()


@dataclasses.dataclass(frozen=True)
class CrashLimits:
    """When a flight counts as crashed.

    Attributes:
        max_position_error: [m] distance from the reference position.
        bounds: [m] half-width of the allowed box around the origin (|x|, |y| and z).
        ground_grace: [s] ground contact is ignored before this time (take-off from the floor).
    """

    max_position_error: float = 3.0
    bounds: float = 20.0
    ground_grace: float = 0.0

    def __post_init__(self):
        if not self.max_position_error > 0 or not self.bounds > 0 or not self.ground_grace >= 0:
            raise ValueError(f"CrashLimits: expected max_position_error > 0, bounds > 0, ground_grace >= 0; "
                             f"got {self}")


@dataclasses.dataclass(frozen=True)
class Step:
    """What a sink sees of control step ``k``.

    Attributes:
        k: step index (0-based). t: [s] time at the start of the step (``plant.time``).
        x_true: ``(13,)`` true state at ``t``. x_est: ``(13,)`` the estimate the controller saw.
        command: what ``controller.step`` returned.
    """

    k: int
    t: float
    x_true: np.ndarray
    x_est: np.ndarray
    command: object


@dataclasses.dataclass(frozen=True)
class Outcome:
    """``steps``: control steps flown; ``stop_reason``: why the run ended early ("" if it did not)."""

    steps: int
    stop_reason: str


StopRule = Callable[[int, float], str]


def crash_reason(plant, x_true, x_des, t: float, limits: CrashLimits) -> str:
    """Why the vehicle at ``x_true`` (13,) counts as crashed against ``x_des`` (13,) at ``t`` [s]
    (the start of the step just flown); "" if it does not."""
    if not np.all(np.isfinite(x_true)):
        return "non-finite state"
    if np.linalg.norm(x_true[P] - x_des[P]) > limits.max_position_error:
        return f"more than {limits.max_position_error} m from the reference"
    if np.any(np.abs(x_true[P]) > limits.bounds):
        return f"outside the {limits.bounds} m box"
    if t >= limits.ground_grace and bool(np.any(plant.ground_contact)):
        return "ground contact"
    return ""


def stop_on_crash(plant, x_des, limits: CrashLimits) -> StopRule:
    """Stop rule of ``almpc fly``: any :func:`crash_reason` of the state after step ``k``,
    compared with the desired state of step ``k + 1`` (``x_des`` ``(steps, 13)``)."""
    last = len(x_des) - 1

    def rule(k: int, t: float) -> str:
        return crash_reason(plant, np.asarray(plant.true_state), x_des[min(k + 1, last)], t, limits)

    return rule


def stop_on_ground_contact(plant) -> StopRule:
    """Stop rule of ``almpc sim``: ground contact (z < 0) after the step, from t = 0, nothing else."""
    return lambda k, t: "ground contact" if bool(np.any(plant.ground_contact)) else ""


def fly_steps(plant, controller, x0, steps: int, *, augment=CONTROLLER_AUGMENT,
              report_applied_input: bool = True, stop: StopRule | None = None,
              on_command: Callable[[Step], None] | None = None, on_step: Callable[[Step], None] | None = None,
              progress: Callable[[int, int], None] | None = None) -> Outcome:
    """Reset ``plant`` at ``x0`` (13,) and ``controller`` at the first estimate; fly ``steps`` steps.

    Args:
        plant: ``reset(x0) -> x_est``, ``step(command, augment) -> x_est``, ``time``,
            ``true_state``, ``info`` (with ``commanded_thrusts`` if the input is reported),
            ``ground_contact`` (for the stop rules).
        controller: ``reset(x_est)``, ``step(t, x_est) -> command``; optional ``augment`` and
            ``observe_applied_input(thrusts (4,))``.
        augment: passed to ``plant.step``; :data:`CONTROLLER_AUGMENT` (default): the controller's
            ``augment`` attribute, None when it has none.
        report_applied_input: call ``controller.observe_applied_input`` after every plant step
            with the thrusts [N] the plant sent to the motors during it (when the method exists).
        stop: ``stop(k, t) -> reason`` after each step (:func:`stop_on_crash`,
            :func:`stop_on_ground_contact`); None flies all steps.
        on_command, on_step: sinks called with the :class:`Step` before / after the plant step.
        progress: ``progress(k, steps)`` after each step that did not stop the run.
    """
    if augment is CONTROLLER_AUGMENT:
        augment = getattr(controller, "augment", None)
    report = getattr(controller, "observe_applied_input", None) if report_applied_input else None
    x_est = plant.reset(x0)
    controller.reset(x_est)
    for k in range(steps):
        t = float(plant.time)
        x_true = np.array(plant.true_state, dtype=float)
        command = controller.step(t, x_est)
        step = Step(k, t, x_true, x_est, command)
        if on_command is not None:
            on_command(step)
        x_est = plant.step(command, augment=augment)
        if report is not None:
            report(np.asarray(plant.info["commanded_thrusts"], float))
        if on_step is not None:
            on_step(step)
        reason = stop(k, t) if stop is not None else ""
        if reason:
            return Outcome(k + 1, reason)
        if progress is not None:
            progress(k, steps)
    return Outcome(steps, "")


__all__ = ["CONTROLLER_AUGMENT", "CrashLimits", "Outcome", "Step", "StopRule", "crash_reason", "fly_steps",
           "stop_on_crash", "stop_on_ground_contact"]
