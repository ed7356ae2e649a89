"""SQP-RTI model predictive control with pluggable (learned, nominal, CasADi) dynamics.

    solver = MPCSolver(MPCConfig.for_vehicle(vehicle, N=20, horizon=1.0), LearnedDynamics(model))
    res = solver.solve(x0, x_ref, u_ref, state_weights=None, last_layer=(W, b))
    res.u0, res.X, res.U, res.status, res.timings, res.as_rates_command()

See docs/mpc.md for the formulation, the design decisions and the measured timings.
"""

from .config import MPCConfig
from .controller import MPCController
from .dynamics import CasadiDynamics, Dynamics, InputPriorDynamics, LearnedDynamics, NominalDynamics
from .solver import MPCResult, MPCSolver, SolveStatus

__all__ = ["MPCConfig", "MPCSolver", "MPCResult", "SolveStatus", "Dynamics", "NominalDynamics",
           "LearnedDynamics", "InputPriorDynamics", "CasadiDynamics", "MPCController"]
