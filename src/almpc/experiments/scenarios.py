"""One flight from names: controller + scenario + reference + vehicle -> :class:`FlightResult`.

    result = fly(FlightSetup(controller="adaptive", scenario="payload", reference="circle"))

The learned controllers use ``model_path`` or the vehicle's shipped model; the UT prior is the
scenario's estimate noise (:func:`almpc.control.controllers.estimate_std_of`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from almpc.control.controllers import (
    CONTROLLER_NAMES,
    CONTROLLER_SPECS,
    ActiveLearningOptions,
    estimate_std_of,
)
from almpc.experiments import closed_loop
from almpc.experiments.closed_loop import CrashLimits, FlightResult, run


@dataclasses.dataclass(frozen=True)
class FlightSetup:
    """Everything that names one flight (all fields validated by the objects they build)."""

    controller: str = "adaptive"
    scenario: str = "default"
    reference: str = "circle"
    vehicle: str = "paper250"
    duration: float = 20.0
    seed: int = 0
    control_dt: float = 0.01
    model_path: str | None = None
    learner: str = "sgd"
    lr: float = 2e-4
    batch_size: int = 20
    altitude: float | None = None
    options: dict = dataclasses.field(default_factory=dict)  # extra ActiveLearningOptions fields

    def __post_init__(self):
        if self.controller not in CONTROLLER_NAMES:
            raise ValueError(f"controller: expected one of {CONTROLLER_NAMES}, got {self.controller!r}")
        if not self.duration > 0:
            raise ValueError(f"duration: expected > 0 s, got {self.duration}")

    @property
    def label(self) -> str:
        return f"{self.controller}_{self.scenario.replace('+', '-')}_{self.reference}_s{self.seed}"


def load_learned_model(vehicle, model_path: str | None, dt: float | None = None):
    """The model file at ``model_path`` (checked against the vehicle) or the shipped one."""
    if model_path is None:
        from almpc.models import shipped_model

        return shipped_model(vehicle.name, "discrete")
    from almpc.models.files import load_model

    return load_model(model_path, vehicle=vehicle, dt=dt)


def build(setup: FlightSetup, model=None):
    """``(controller, plant, reference, scenario)`` of a setup (``model`` overrides the file)."""
    from almpc.control.controllers import make_controller
    from almpc.control.references import get_reference
    from almpc.sim import Plant, get_scenario
    from almpc.systems.vehicles import get_vehicle

    vehicle = get_vehicle(setup.vehicle)
    scenario = get_scenario(setup.scenario, seed=setup.seed, vehicle=vehicle)
    ref_options = {} if setup.altitude is None else {"altitude": setup.altitude}
    ref = get_reference(setup.reference, vehicle=vehicle, **ref_options)
    spec = CONTROLLER_SPECS[setup.controller]
    if spec.learned and model is None:
        model = load_learned_model(vehicle, setup.model_path)
    delay = scenario.estimate_delay_steps + scenario.command_delay_steps
    # setup.options (e.g. `--options '{"learner": "rls"}'`) override the setup's own learner fields
    fields = {"learner": setup.learner, "lr": setup.lr, "batch_size": setup.batch_size,
              "input_delay_steps": delay, "estimate_std": estimate_std_of(scenario), **setup.options}
    options = ActiveLearningOptions(**fields)
    controller = make_controller(setup.controller, vehicle, ref, model=model, options=options,
                                 control_dt=setup.control_dt)
    plant = Plant(vehicle, scenario, control_dt=setup.control_dt)
    return controller, plant, ref, scenario


def fly(setup: FlightSetup, *, model=None, out_dir=None, plot: bool = False,
        limits: CrashLimits | None = None) -> FlightResult:
    """Build and run one flight; with ``out_dir`` the log (and optionally a PNG) go there."""
    controller, plant, ref, _ = build(setup, model)
    out = None if out_dir is None else Path(out_dir) / setup.label
    result = run(controller, plant, ref, setup.duration, limits=limits, out=out,
                 labels={"controller": setup.controller, "scenario": setup.scenario,
                         "reference": setup.reference})
    if out is not None and plot:
        closed_loop.plot(result, out)
    return result
