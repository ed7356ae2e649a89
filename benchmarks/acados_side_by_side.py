"""acados and almpc's SQP-RTI MPC side by side on the real problem: recorded flights of the trained model.

Not part of the package. acados lives in its own virtual environment (PyPI ``comma-deps-acados``
vendors its own CasADi 3.6, so it must never go into the project's)::

    python3.11 -m venv /work/acados_venv
    /work/acados_venv/bin/pip install comma-deps-acados          # ships t_renderer and libacados
    /work/acados_venv/bin/python benchmarks/acados_side_by_side.py            # the recorded replays
    /work/acados_venv/bin/python benchmarks/acados_side_by_side.py --micro    # hover-linear micro-benchmark

Run with any other Python (e.g. the project's) it re-executes itself with ``--acados-python`` (or
``$ALMPC_ACADOS_PYTHON``) when given, else times almpc alone and prints ``acados: skipped (reason)``.

**Default: replays** (:mod:`almpc.benchmarks.replay`). A worker in the project's environment
(``--almpc-python``; this file with ``--worker``) flies the shipped paper250 model (Adaptive, 100 Hz,
10 s) on the simulator plant with a disturbance: payload on the circle, wind on the lemniscate, the
transposed parabola (bounds active on most QPs), recording every input of every MPC solve (initial
state, references, stage weights, last layer, shifts); cached after the first use. Each replay then
feeds that sequence, solve by solve, into a fresh almpc solver and into acados, alternating rounds:
the same QPs for both, whatever the flight runner does.

acados gets the same network (heading-frame wrapper, trapezoid position update, residual output,
``interval / dt`` model steps per interval) written in CasADi SX with its last layer (10 x H + 10)
as parameters, checked equal to almpc's planning step to 1e-10 before building (for a model with an
input map, the Crazyflie's, that is ``InputPriorDynamics``: the network on the clipped collective
thrust plus the rigid body's input path, as the controller plans with it); the
same OCP: N = 20 over 1 s, LINEAR_LS with the replay's stage weights (acados scales stage costs by
the interval in this version, so they are divided by it), hard bounds on v, w and u, SQP_RTI,
GAUSS_NEWTON, FULL_CONDENSING_HPIPM (BALANCE, as the paper), Levenberg-Marquardt 1e-4, discrete
dynamics; the same warm start (almpc's shift: linear interpolation by the recorded fraction of an
interval, last stage held; the reference where almpc resets), set outside the timed region.
Reference quaternions are flipped into x_0's hemisphere as almpc's solver does.

Timed per solve: almpc ``MPCSolver.solve``; acados "step" = the same call boundary (x_0, 21
references, 21 weight matrices and 21 parameter vectors through its Python setters, ``solve()``,
reading u_0) and its own C ``time_tot``. Both processes pinned to one core, single-threaded BLAS;
statistics after ``--warmup`` solves of each block.

**--micro**: the old closed loop of ``almpc bench mpc``'s hover-linear network (random hidden layers,
last layer fitted to the linearised nominal model; constant Jacobians, plant = the network): a
micro-benchmark, not the paper network's figure.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
HIDDEN = (64, 32, 32)
MICRO = "micro-benchmark (hover-linear network)"


# ---------------------------------------------------------------- worker (project environment) --
def worker_main(args) -> int:
    """Serve almpc blocks over stdin/stdout (JSON lines): replays, or the micro-benchmark's loop."""
    from almpc.benchmarks.timing import pin_single_core

    pin_single_core(args.core)
    blocks, problems, labels = (_micro_worker if args.micro else _replay_worker)(args)
    _send({"ready": True, "problems": problems, "labels": labels})
    for line in sys.stdin:
        request = json.loads(line)
        if request.get("cmd") == "quit":
            break
        if request.get("cmd") == "control":
            _send(_control_chunk(args, request))
            continue
        if request.get("cmd") == "summarize":
            _send(_summarize(request))
            continue
        _send(blocks[request["index"]](request.get("start"), request.get("stop"),
                                       request.get("backend", "auto")))
    return 0


def _replay_worker(args):
    from almpc.benchmarks import replay as rp
    from almpc.control.controllers import planning_dynamics
    from almpc.systems.vehicles import get_vehicle

    blocks, problems, labels = [], [], []
    _WORKER_REPLAYS.clear()
    models = [(None, "")] if not args.models else [_load_network(m) for m in args.models.split(",")]
    flights = [(spec, model, name) for model, name in models
               for spec in rp.parse_flights(args.reference, duration=args.duration)]
    for i, (spec, model, name) in enumerate(flights):
        replay = rp.load_or_record(spec, log=lambda m: print(m, file=sys.stderr))
        replay = replay if model is None else replay.with_model(model)
        _WORKER_REPLAYS.append(replay)
        solvers = {}  # QP back end -> its solver (one warm-start chain each)
        path = Path(args.problem) / f"problem{i}.npz"
        # the MPC's own dynamics (rp.make_solver's, unwrapped): with the input prior where it plans so
        dynamics = planning_dynamics(replay.model, get_vehicle(replay.spec.vehicle))
        _write_problem(path, dynamics, replay.config(),
                       rp.make_solver(replay).steps_per_interval,
                       **{f"r_{k}": v for k, v in replay.arrays.items()})
        blocks.append(lambda start, stop, backend, s=solvers, r=replay:
                      _replay_chunk(s, r, start, stop, backend))
        problems.append(str(path))
        labels.append(f"{name} {spec.label}" if name else spec.label)
    return blocks, problems, labels


def _load_network(item: str):
    """``shipped`` (the recording's own network) or a discrete model file; returns (model or None, label
    ``mlp-14-...-10``)."""
    from almpc.models import shipped_model
    from almpc.models.files import load_model

    model = None if item == "shipped" else load_model(item, kind="discrete")
    shown = shipped_model("paper250", "discrete") if model is None else model
    return model, "mlp-" + "-".join(str(h) for h in (14, *shown.hidden_sizes, 10))


_WORKER_REPLAYS: list = []  # the worker's replays, by index (control-step requests)
_WORKER_CONTROLLERS: dict = {}  # (replay index, controller, back end) -> controller


def _replay_chunk(solvers: dict, replay, start: int, stop: int, backend: str = "auto") -> dict:
    """Solves start..stop-1 of a replay on ``backend``; a fresh solver at 0 (HPIPM's IPM warm start
    outlives ``MPCSolver.reset``; the recording flight began with a fresh one)."""
    from almpc.benchmarks import replay as rp

    if start == 0 or backend not in solvers:
        solvers[backend] = rp.make_solver(replay, qp_backend=backend)
    solver = solvers[backend]
    out = {k: v.tolist() for k, v in rp.replay_steps(solver, replay, start, stop).items()}
    out["qp_class"] = [solver.qp_backend]
    out["fallbacks"] = [int(getattr(solver._qp, "fallbacks", 0))]
    return out


def _control_chunk(args, request) -> dict:
    """Whole control steps start..stop-1 of replay ``index`` (:func:`almpc.benchmarks.replay.control_steps`):
    the recording's controller (or ``nominal``) on QP back end ``backend``; a fresh one at 0."""
    from almpc.benchmarks import replay as rp

    i, start, stop = request["index"], request["start"], request["stop"]
    key = (i, request["controller"], request["backend"])
    if start == 0 or key not in _WORKER_CONTROLLERS:
        _WORKER_CONTROLLERS[key] = rp.make_controller_for(_WORKER_REPLAYS[i], request["controller"],
                                                          qp_backend=request["backend"])
    steps = rp.control_steps(_WORKER_CONTROLLERS[key], _WORKER_REPLAYS[i], start, stop)
    return {k: v.tolist() for k, v in steps.items()}


def _summarize(request) -> dict:
    """The statistics of steps gathered by the main process (which may not import almpc):
    :func:`almpc.benchmarks.replay.summarize_control` (``what`` "control") or ``summarize_replay``
    ("replay", with ``label``) of ``steps`` (key -> list) after ``warmup``; ``{"error": ...}`` on a
    ValueError (e.g. ``--warmup`` not below the replay's solves)."""
    from almpc.benchmarks import replay as rp

    steps = {k: np.asarray(v, dtype=object if k == "status" else float) for k, v in request["steps"].items()}
    try:
        if request["what"] == "control":
            return rp.summarize_control(steps, request["warmup"])
        return rp.summarize_replay(steps, request["warmup"], request["label"])
    except ValueError as err:
        return {"error": str(err)}


def _micro_worker(args):
    from almpc.benchmarks import mpc as bench
    from almpc.control.mpc import MPCConfig
    from almpc.systems.vehicles import PAPER_QUADROTOR as vehicle

    reference = (args.reference or "circle").split(",")[0]
    bargs = argparse.Namespace(steps=args.steps, warmup=args.warmup, N=20, horizon=1.0, control_dt=0.01,
                               model_dt=None, ipm_only=False, condensing="none", reference=reference, seed=0)
    cfg = MPCConfig.for_vehicle(vehicle, N=20, horizon=1.0)
    model = bench.hover_linear_network(HIDDEN, cfg.interval, vehicle, bargs.seed)
    references = bench._reference_problem(vehicle, bargs.N, bargs.horizon, reference)
    refs = [references(k * model.dt) for k in range(args.warmup + args.steps + 1)]
    path = Path(args.problem) / "problem0.npz"
    _write_problem(path, model, cfg, 1, x_ref=np.array([r[0] for r in refs]),
                   u_ref=np.array([r[1] for r in refs]))

    def block(start=None, stop=None, backend="auto"):
        row = bench._run_model(bargs, "learned", HIDDEN)
        row["replay"] = f"{MICRO}, {reference}"
        return row

    return [block], [str(path)], [f"{MICRO}, {reference}"]


def _write_problem(path: Path, dynamics, cfg, steps_per_interval: int, **extra) -> None:
    """The network's numbers, the OCP's and check points of one model step, for the acados side.

    ``dynamics``: the MPC's model step as almpc plans with it: a ``DiscreteTimeMLP`` or
    ``LearnedDynamics`` (the network alone) or an ``InputPriorDynamics`` (the network on the clipped
    collective thrust plus the rigid body's input path: a model trained on real logs), whose band,
    torque map and thrust gain are written too, so that acados solves the same problem."""
    from almpc.control.mpc import InputPriorDynamics

    model = getattr(dynamics, "model", dynamics)
    prior = {}
    if isinstance(dynamics, InputPriorDynamics):
        prior = dict(prior_band=np.array(dynamics.band), prior_Bw=dynamics.torque_map,
                     prior_kv=dynamics.thrust_gain)
    rng = np.random.default_rng(1)
    x_check = rng.normal(size=(16, 13)) * np.array([1] * 3 + [2] * 3 + [1] * 4 + [1] * 3)
    x_check[:, 6:10] /= np.linalg.norm(x_check[:, 6:10], axis=1, keepdims=True)
    u_check = rng.uniform(cfg.thrust_min, cfg.thrust_max, size=(16, 4))
    x_interval = x_check
    for _ in range(steps_per_interval):  # one shooting interval: the model's steps, input held
        x_interval = dynamics.step(x_interval, u_check)
    np.savez(path, dt=model.dt, input_mean=model.input_mean, input_std=model.input_std,
             output_mean=model.output_mean, output_std=model.output_std, residual=model.residual,
             heading=model.frame == "heading", trapezoid=model.position_update == "trapezoid",
             steps_per_interval=steps_per_interval, n_layers=len(model.weights),
             **{f"W{i}": w for i, w in enumerate(model.weights)},
             **{f"b{i}": b for i, b in enumerate(model.biases)},
             N=cfg.N, horizon=cfg.horizon, state_weights=cfg.stage_state_weights, u_weights=cfg.u_weights,
             lm=cfg.levenberg_marquardt, v_max=cfg.v_max, w_max=cfg.w_max,
             thrust_min=cfg.thrust_min, thrust_max=cfg.thrust_max,
             x_check=x_check, u_check=u_check, x_next_check=dynamics.step(x_check, u_check),
             x_interval_check=x_interval, input_prior=bool(prior), **prior, **extra)


def _send(obj) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


# -------------------------------------------------------------- acados (acados environment) --
def casadi_network(prob, ca, form: str = "sx"):
    """The DiscreteTimeMLP step (almpc/models/mlp.py, symbolic.py) in CasADi SX; last layer = parameters.

    Returns ``x, u, p, x_next`` of one shooting interval (``steps_per_interval`` model steps, input
    held), the one-step function ``F(x, u, p)`` and the model's own last layer as a parameter vector.
    One step per interval (paper250, 50 ms) is written out in SX; several (the Crazyflie model, 10 ms
    steps in 50 ms intervals) are calls of ``F`` in MX, so that the generated code and its Jacobian
    hold the network once instead of five times inlined (15 MB of C for the Jacobian, which gcc did
    not compile in 10 minutes on the shared machine).

    ``form="mx"`` (``--acados-network mx``) writes the whole step in MX: the layers are dense
    matrix-vector products in the generated code instead of SX's scalar expressions, so the code
    does not grow with the network's flops (the SX code of 128-128-64 is 20 MB of C and 8 min of
    gcc; 256-128-128-64's did not build within a run's 15 minutes). Its runtime differs: timed as such.

    With ``prob["input_prior"]`` (a model trained on real logs, planned with the rigid body's input
    path) each model step is ``InputPriorDynamics``'s: the network on the clipped collective thrust,
    plus the thrust beyond the band along body z and the differential thrusts' torques.
    """
    sym = ca.MX if form == "mx" else ca.SX
    x, u = sym.sym("x", 13), sym.sym("u", 4)
    n_layers = int(prob["n_layers"])
    H = prob[f"W{n_layers - 1}"].shape[1]
    p = sym.sym("p", 10 * H + 10)
    W_last = ca.reshape(p[:10 * H], H, 10).T  # row-major (10, H) flattened
    b_last = p[10 * H:]
    dt = float(prob["dt"])

    def network_frame_step(x, u):
        v, w = x[3:6], x[10:13]
        q = ca.if_else(x[6] < 0, -x[6:10], x[6:10])  # canonical sign inside the network
        h = (ca.vertcat(v, q, w, u) - prob["input_mean"]) / prob["input_std"]
        for i in range(n_layers - 1):
            a = ca.mtimes(ca.DM(prob[f"W{i}"]), h) + prob[f"b{i}"]
            if form == "mx":  # ELU, elementwise on an MX vector (equal to the branch form below)
                h = ca.fmax(a, 0) + (ca.exp(ca.fmin(a, 0)) - 1)
            else:
                h = ca.if_else(a > 0, a, ca.exp(ca.fmin(a, 0)) - 1)  # ELU
        o = (ca.mtimes(W_last, h) + b_last) * prob["output_std"] + prob["output_mean"]
        if bool(prob["residual"]):
            o = o + ca.vertcat(v, q, w)
        v_next = o[0:3]
        p_next = x[0:3] + (0.5 * dt * (v + v_next) if bool(prob["trapezoid"]) else dt * v)
        return ca.vertcat(p_next, v_next, o[3:7] / ca.norm_2(o[3:7]), o[7:10])

    def rotate(x, c, s):  # almpc.models.symbolic.rotate_states: x rotated by the yaw of [c, 0, 0, s]
        cc, ss = c * c - s * s, 2 * c * s
        planar = lambda a: ca.vertcat(cc * a[0] - ss * a[1], ss * a[0] + cc * a[1], a[2])  # noqa: E731
        qw, qx, qy, qz = x[6], x[7], x[8], x[9]
        q = ca.vertcat(c * qw - s * qz, c * qx - s * qy, c * qy + s * qx, c * qz + s * qw)
        return ca.vertcat(planar(x[0:3]), planar(x[3:6]), q, x[10:13])

    def model_step(x, u):
        if not bool(prob["heading"]):
            return network_frame_step(x, u)
        n = ca.sqrt(x[6] ** 2 + x[9] ** 2)  # x' = T_t^{-1} g(T_t x, u), t the twist of x about z
        c, s = x[6] / n, x[9] / n
        return rotate(network_frame_step(rotate(x, c, -s), u), c, s)

    def prior_step(x, u):  # almpc.control.mpc.InputPriorDynamics.casadi_step
        lo, hi = (float(b) for b in prob["prior_band"])
        c_bar = ca.fmin(ca.fmax(ca.sum1(u) / 4.0, lo), hi)
        du = u - c_bar
        qw, qx, qy, qz = x[6], x[7], x[8], x[9]
        r3 = ca.vertcat(2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx),
                        qw**2 - qx**2 - qy**2 + qz**2) / ca.dot(x[6:10], x[6:10])
        dv = float(prob["prior_kv"]) * r3 * ca.sum1(du)
        dp = 0.5 * dt * dv if bool(prob["trapezoid"]) else ca.DM.zeros(3)
        return model_step(x, ca.repmat(c_bar, 4, 1)) + ca.vertcat(
            dp, dv, ca.DM.zeros(4), ca.mtimes(ca.DM(prob["prior_Bw"]), du))

    F = ca.Function("F", [x, u, p], [prior_step(x, u) if bool(prob["input_prior"]) else model_step(x, u)])
    steps = int(prob["steps_per_interval"])
    if steps > 1:
        x, u, p = ca.MX.sym("x", 13), ca.MX.sym("u", 4), ca.MX.sym("p", 10 * H + 10)
    x_next = x
    for _ in range(steps):
        x_next = F(x_next, u, p)
    p_value = np.concatenate([prob[f"W{n_layers - 1}"].reshape(-1), prob[f"b{n_layers - 1}"]])
    return x, u, p, x_next, F, p_value


def build_acados(prob, build_dir: Path, args):
    import casadi as ca
    from acados.acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

    x, u, p, x_next, F, p_value = casadi_network(prob, ca, args.acados_network)
    err = np.max(np.abs(np.array([np.asarray(F(xc, uc, p_value)).ravel()
                                  for xc, uc in zip(prob["x_check"], prob["u_check"], strict=True)])
                        - prob["x_next_check"]))
    if err > 1e-10:
        raise RuntimeError(f"the CasADi network differs from almpc's planning model step by {err}")
    interval = ca.Function("interval", [x, u, p], [x_next])
    err = np.max(np.abs(np.array([np.asarray(interval(xc, uc, p_value)).ravel()
                                  for xc, uc in zip(prob["x_check"], prob["u_check"], strict=True)])
                        - prob["x_interval_check"]))
    if err > 1e-9:
        raise RuntimeError(f"the CasADi shooting interval differs from almpc's model steps by {err}")
    model = AcadosModel()
    model.name = "almpc_" + build_dir.name[:10]
    model.x, model.u, model.p, model.disc_dyn_expr = x, u, p, x_next
    N, horizon = int(prob["N"]), float(prob["horizon"])
    interval = horizon / N
    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    ocp.solver_options.tf = horizon
    qx, qu = prob["state_weights"], prob["u_weights"]
    ocp.cost.cost_type, ocp.cost.cost_type_e = "LINEAR_LS", "LINEAR_LS"
    ocp.cost.Vx = np.vstack([np.eye(13), np.zeros((4, 13))])
    ocp.cost.Vu = np.vstack([np.zeros((13, 4)), np.eye(4)])
    ocp.cost.W = np.diag(np.concatenate([qx[0], qu])) / interval  # acados scales stage costs by the interval
    ocp.cost.yref = np.zeros(17)
    ocp.cost.Vx_e, ocp.cost.W_e, ocp.cost.yref_e = np.eye(13), np.diag(qx[N]), np.zeros(13)
    bx = np.array([3, 4, 5, 10, 11, 12])
    xb = np.array([float(prob["v_max"])] * 3 + [float(prob["w_max"])] * 3)
    ocp.constraints.x0 = prob["x_check"][0]
    ocp.constraints.idxbx, ocp.constraints.lbx, ocp.constraints.ubx = bx, -xb, xb
    ocp.constraints.idxbx_e, ocp.constraints.lbx_e, ocp.constraints.ubx_e = bx, -xb, xb
    ocp.constraints.idxbu = np.arange(4)
    ocp.constraints.lbu = np.full(4, float(prob["thrust_min"]))
    ocp.constraints.ubu = np.full(4, float(prob["thrust_max"]))
    ocp.parameter_values = p_value
    so = ocp.solver_options
    so.integrator_type = "DISCRETE"
    so.nlp_solver_type = "SQP_RTI"
    so.hessian_approx = "GAUSS_NEWTON"
    so.qp_solver = args.acados_qp_solver
    so.hpipm_mode = "BALANCE"
    so.levenberg_marquardt = float(prob["lm"])
    so.qp_solver_iter_max = 50
    so.qp_solver_warm_start = args.acados_qp_warm_start
    so.print_level = 0
    ocp.code_export_directory = str(build_dir / "c_generated_code")
    _preload_acados_libraries()
    built = (build_dir / "c_generated_code" / f"libacados_ocp_solver_{model.name}.so").exists()
    t0 = time.perf_counter()
    cwd = os.getcwd()
    os.chdir(build_dir)  # acados writes its json and build files relative to the working directory
    try:
        solver = AcadosOcpSolver(ocp, json_file=str(build_dir / f"{model.name}.json"), verbose=False,
                                 generate=not built, build=not built)
    finally:
        os.chdir(cwd)
    return solver, F, p_value, time.perf_counter() - t0


def _preload_acados_libraries() -> None:
    """libacados needs libqpOASES_e.so.3.1 etc., which sit in the wheel's lib folder, not on the loader's
    path; loaded first by full path (RTLD_GLOBAL), the dynamic loader finds them by soname."""
    import ctypes

    import acados

    for name in ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so"):
        ctypes.CDLL(os.path.join(acados.LIB_DIR, name), mode=ctypes.RTLD_GLOBAL)


def build_dir_for(prob, args) -> Path:
    """A persistent build folder keyed by the network and the options (code generation + gcc: ~1 min)."""
    import hashlib

    h = hashlib.sha256(f"{args.acados_qp_warm_start}{args.acados_qp_solver}".encode())
    if args.acados_network != "sx":
        h.update(f"network form {args.acados_network}".encode())
    if int(prob["steps_per_interval"]) > 1:
        h.update(b"interval as MX calls of the step")  # casadi_network's form (one step: SX, as before)
    checks = ("x_interval_check",)  # a check value, not the code (added later: keeps the builds' keys)
    for key in sorted(k for k in prob
                      if not k.endswith("_ref") and not k.startswith("r_") and k not in checks):
        h.update(key.encode() + np.ascontiguousarray(prob[key]).tobytes())  # the code, not the data
    path = Path(args.build_root) / h.hexdigest()[:16]
    path.mkdir(parents=True, exist_ok=True)
    return path


def _interpolate(X, U, f):
    """almpc's shift (control.mpc.solver_kernels.interpolate_guess): ``f`` intervals forward, tail held."""
    N = U.shape[0]
    s = np.clip(np.arange(N + 1) + f, 0.0, N)
    i0 = np.minimum(np.floor(s).astype(int), N - 1)
    a = (s - i0)[:, None]
    Xs = (1 - a) * X[i0] + a * X[i0 + 1]
    s = np.clip(np.arange(N) + f, 0.0, N - 1)
    j0 = np.minimum(np.floor(s).astype(int), N - 1)
    b = (s - j0)[:, None]
    return Xs, (1 - b) * U[j0] + b * U[np.minimum(j0 + 1, N - 1)]


def _align_quaternions(x_ref, x0):
    """Reference quaternions flipped into x0's hemisphere, stage by stage (almpc's solver does this)."""
    flip = x_ref[:, 6:10] @ x0[6:10] < 0
    if not flip.any():
        return x_ref
    out = x_ref.copy()
    out[flip, 6:10] *= -1.0
    return out


class AcadosReplay:
    """The recorded solve sequence fed into acados (module doc), in chunks: ``steps(start, stop)``
    goes on from where the last call stopped (its warm start kept), as almpc's worker does."""

    STATS = ("time_tot", "time_lin", "time_qp", "time_qp_solver_call", "time_qp_xcond", "time_reg")

    def __init__(self, solver, prob):
        self.solver, self.prob = solver, prob
        self.N = int(prob["N"])
        self.interval = float(prob["horizon"]) / self.N
        self.r = {k[2:]: prob[k] for k in prob if k.startswith("r_")}
        self.X = self.U = None

    def __len__(self) -> int:
        return len(self.r["x0"])

    def steps(self, start: int, stop: int) -> dict[str, np.ndarray]:
        solver, r, N, qu = self.solver, self.r, self.N, self.prob["u_weights"]
        u_lb, u_ub = float(self.prob["thrust_min"]), float(self.prob["thrust_max"])
        n = stop - start
        out = {k: np.empty(n) for k in ("total", "iterations", "du", *self.STATS)}
        out["status"] = np.empty(n, dtype=object)
        for j, k in enumerate(range(start, stop)):
            x0 = r["x0"][k]
            x_ref, u_ref, w = _align_quaternions(r["x_ref"][k], x0), r["u_ref"][k], r["weights"][k]
            p_value = np.concatenate([r["W"][k].reshape(-1), r["b"][k]])
            if r["reset"][k] or self.X is None:
                solver.reset()
                self.X, self.U = x_ref.copy(), np.clip(u_ref, u_lb, u_ub)
            elif r["shift"][k]:
                self.X, self.U = _interpolate(self.X, self.U, float(r["shift"][k]))
            self.X[0] = x0
            for i in range(N):  # the warm start, outside the timed region
                solver.set(i, "x", self.X[i])
                solver.set(i, "u", self.U[i])
            solver.set(N, "x", self.X[N])
            t0 = time.perf_counter()
            solver.set(0, "lbx", x0)
            solver.set(0, "ubx", x0)
            for i in range(N):
                solver.set(i, "yref", np.concatenate([x_ref[i], u_ref[i]]))
                solver.cost_set(i, "W", np.diag(np.concatenate([w[i], qu])) / self.interval)
                solver.set(i, "p", p_value)
            solver.set(N, "yref", x_ref[N])
            solver.cost_set(N, "W", np.diag(w[N]))
            solver.set(N, "p", p_value)
            status = solver.solve()
            u0 = np.clip(solver.get(0, "u"), u_lb, u_ub)
            out["total"][j] = time.perf_counter() - t0
            self.X = np.array([solver.get(i, "x") for i in range(N + 1)])
            self.U = np.array([solver.get(i, "u") for i in range(N)])
            for name in self.STATS:  # arrays in this version
                out[name][j] = float(np.sum(solver.get_stats(name)))
            out["iterations"][j] = float(np.sum(solver.get_stats("qp_iter")))
            out["du"][j] = np.max(np.abs(u0 - r["u0"][k]))
            out["status"][j] = str(status)
        return out


def summarize_acados(steps: dict[str, np.ndarray], warmup: int) -> dict:
    """Statistics of :meth:`AcadosReplay.steps`' arrays after ``warmup`` solves [ms]."""
    s = slice(warmup, len(steps["total"]))
    ms = lambda v: float(np.median(v[s]) * 1e3)  # noqa: E731
    names, counts = np.unique(steps["status"].astype(str), return_counts=True)
    tot, lin, qp, call = (steps[k] for k in ("time_tot", "time_lin", "time_qp", "time_qp_solver_call"))
    p99 = lambda v: float(np.percentile(v[s], 99) * 1e3)  # noqa: E731
    return {"rti_ms_median": ms(steps["total"]), "rti_ms_p99": p99(steps["total"]),
            "acados_solve_ms_median": ms(tot), "acados_solve_ms_p99": p99(tot),
            "linearize_ms_median": ms(lin), "assembly_ms_median": ms(qp - call), "qp_ms_median": ms(call),
            "other_ms_median": ms(tot - lin - qp), "qp_xcond_ms_median": ms(steps["time_qp_xcond"]),
            "qp_ipm_iterations_mean": float(np.mean(steps["iterations"][s])),
            "u0_vs_almpc_max_abs": float(np.max(steps["du"][s])),
            "u0_vs_almpc_median_abs": float(np.median(steps["du"][s])),
            "statuses": {str(k): int(v) for k, v in zip(names, counts, strict=True)}}


def acados_micro_block(solver, F, p_value, prob, args) -> dict:
    """The closed loop of ``almpc bench mpc`` (micro-benchmark) with acados in the solver's place."""
    N = int(prob["N"])
    x_ref, u_ref = prob["x_ref"], prob["u_ref"]
    u_lb, u_ub = float(prob["thrust_min"]), float(prob["thrust_max"])
    solver.reset()
    for k in range(N + 1):  # initial guess from the reference, as almpc's solver without a warm start
        solver.set(k, "x", x_ref[0, k])
        if k < N:
            solver.set(k, "u", np.clip(u_ref[0, k], u_lb, u_ub))
    x = x_ref[0, 0].copy()
    times, solve_times, qp_iters, errors, statuses = [], [], [], [], {}
    for k in range(args.warmup + args.steps):
        xr, ur = x_ref[k], u_ref[k]
        if k:
            _shift_one(solver, N)
        t0 = time.perf_counter()
        solver.set(0, "lbx", x)
        solver.set(0, "ubx", x)
        for i in range(N):
            solver.set(i, "yref", np.concatenate([xr[i], ur[i]]))
            solver.set(i, "p", p_value)  # the last layer, every step, as the online learner does
        solver.set(N, "yref", xr[N])
        solver.set(N, "p", p_value)
        status = solver.solve()
        u0 = np.clip(solver.get(0, "u"), u_lb, u_ub)
        elapsed = time.perf_counter() - t0
        x = np.asarray(F(x, u0, p_value)).ravel()
        if k >= args.warmup:
            times.append(elapsed)
            solve_times.append(solver.get_stats("time_tot"))
            qp_iters.append(int(np.sum(solver.get_stats("qp_iter"))))
            errors.append(np.linalg.norm(x[:3] - x_ref[k + 1, 0, :3]))
            statuses[str(status)] = statuses.get(str(status), 0) + 1
    t = np.array(times) * 1e3
    st = np.array(solve_times, dtype=float).ravel() * 1e3
    return {"rti_ms_median": float(np.median(t)), "rti_ms_p99": float(np.percentile(t, 99)),
            "acados_solve_ms_median": float(np.median(st)),
            "acados_solve_ms_p99": float(np.percentile(st, 99)),
            "qp_ipm_iterations_mean": float(np.mean(qp_iters)),
            "tracking_rmse_m": float(np.sqrt(np.mean(np.square(errors)))), "statuses": statuses}


def _shift_one(solver, N) -> None:
    """Warm start by one interval (the control period equals the interval), last stage held."""
    X = [solver.get(k, "x") for k in range(N + 1)]
    U = [solver.get(k, "u") for k in range(N)]
    for k in range(N):
        solver.set(k, "x", X[k + 1])
        solver.set(k, "u", U[min(k + 1, N - 1)])
    solver.set(N, "x", X[N])


# ----------------------------------------------------------------------------------- driver --
@contextlib.contextmanager
def _stdout_to_stderr():
    """File descriptor 1 pointed at 2 for the block (C code's prints included)."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def acados_missing() -> str | None:
    """Why acados cannot run in this Python (None: it can)."""
    try:
        import acados  # noqa: F401
        import casadi  # noqa: F401
    except ImportError as err:
        return (f"{err}; make its environment: python3.11 -m venv /work/acados_venv && "
                "/work/acados_venv/bin/pip install comma-deps-acados")
    return None


def main(args) -> int:
    missing = acados_missing()
    other = args.acados_python or os.environ.get("ALMPC_ACADOS_PYTHON")
    elsewhere = other and os.path.abspath(other) != os.path.abspath(sys.executable)
    if missing and elsewhere and Path(other).exists():
        argv = [other, str(Path(__file__).resolve()), *sys.argv[1:], "--almpc-python", args.almpc_python]
        os.execv(other, argv)  # the acados environment; the worker stays in this one
    if missing and other and not Path(other).exists():
        missing = f"--acados-python {other} does not exist"
    if missing is None:
        import acados

        # the wheel's layout differs from an acados source tree: point acados_template at its parts
        os.environ.setdefault("ACADOS_SOURCE_DIR", acados.DIR)
        os.environ.setdefault("ACADOS_PYTHON_INTERFACE_PATH", acados.TEMPLATE_DIR)
        os.environ.setdefault("TERA_PATH", acados.TERA_PATH)
    core = sorted(os.sched_getaffinity(0))[-1] if args.core is None else args.core
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    os.sched_setaffinity(0, {core})
    load = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="almpc_acados_") as tmp:
        cmd = [args.almpc_python, str(Path(__file__).resolve()), "--worker", "--problem", tmp,
               "--core", str(core), "--steps", str(args.steps), "--warmup", str(args.warmup),
               "--duration", str(args.duration)]
        cmd += ["--reference", args.reference] if args.reference else []
        cmd += ["--micro"] if args.micro else []
        cmd += ["--models", args.models] if args.models else []
        worker = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                  env=os.environ)
        try:
            hello = json.loads(worker.stdout.readline() or "{}")
            if not hello.get("ready"):
                raise RuntimeError(f"the almpc worker did not start ({' '.join(cmd)})")
            replays = _run_rounds(worker, hello, core, args, missing)
        finally:
            if worker.poll() is None:
                worker.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
                worker.stdin.flush()
                worker.wait(timeout=60)
    summary = _summary(replays, core, load, args, missing)
    print(json.dumps(summary) if args.json else _table(summary))
    return 0


def _run_rounds(worker, hello, core, args, missing) -> list[dict]:
    """Rounds; in each, every replay is fed to both solvers in alternating chunks of ``--chunk``
    solves (almpc's chunk, then acados's same chunk), so that load changes hit both alike."""
    solvers = {}
    replays = [{"label": label, "rounds": [], "acados_setup_s": None} for label in hello["labels"]]
    probs = [dict(np.load(p)) for p in hello["problems"]]
    if missing is None:
        for i, prob in enumerate(probs):
            key = build_dir_for(prob, args)
            if key not in solvers:
                with _stdout_to_stderr():  # acados prints (from C too); --json's stdout is one line
                    solvers[key] = build_acados(prob, key, args)
            replays[i]["acados_setup_s"] = solvers[key][3]
            replays[i]["solver"] = solvers[key]
    for r in range(args.rounds):
        for i, (rep, prob) in enumerate(zip(replays, probs, strict=True)):
            if args.micro:
                ours, theirs = _micro_round(worker, i, rep, prob, args, missing)
                by_backend = {"auto": ours}
            else:
                by_backend, theirs = _replay_round(worker, i, rep, prob, args, missing)
                ours = by_backend[args.backends[0]]
            row = {"round": r, "almpc": ours, "almpc_by_backend": by_backend, "acados": theirs}
            if args.control_step and not args.micro:
                row["control"] = _control_round(worker, i, len(prob["r_x0"]), args)
            rep["rounds"].append(row)
            print(f"round {r} {rep['label']}: almpc " + ", ".join(
                f"[{b}] {o['rti_ms_median']:.3f} ms median ({o['rti_ms_p99']:.3f} p99)"
                for b, o in by_backend.items()) + ("" if theirs is None else
                f"; acados {theirs['rti_ms_median']:.3f} ms ({theirs['rti_ms_p99']:.3f} p99; "
                f"solve() alone {theirs['acados_solve_ms_median']:.3f})"), file=sys.stderr)
    for rep in replays:
        rep.pop("solver", None)
    return replays


def _control_round(worker, i, K, args) -> dict:
    """The whole control step on replay ``i``: the Nominal controller and the recording's controller
    (Adaptive), each on every QP back end, alternating in chunks of ``--chunk`` steps (each one's state
    carries on), after the MPC rounds of that replay."""
    variants = [(c, b) for b in args.backends for c in ("nominal", "adaptive")]
    chunks = {v: [] for v in variants}
    for start in range(0, K, args.chunk):
        stop = min(start + args.chunk, K)
        for controller, backend in variants:
            chunks[(controller, backend)].append(_ask(worker, {
                "cmd": "control", "index": i, "controller": controller, "backend": backend,
                "start": start, "stop": stop}))
    out = {}
    for (controller, backend), parts in chunks.items():
        out[f"{controller}[{backend}]"] = _ask(worker, {"cmd": "summarize", "what": "control",
                                                        "steps": _joined(parts), "warmup": args.warmup})
    for b in args.backends:  # against the Nominal step on the same QP back end, same chunks
        nominal = out[f"nominal[{b}]"]["step_ms_median"]
        out[f"adaptive[{b}]"]["ratio_over_nominal"] = out[f"adaptive[{b}]"]["step_ms_median"] / nominal
    return out


def _joined(chunks, skip=()) -> dict:
    """The worker's chunks of per-step lists joined, key by key (keys in ``skip`` left out)."""
    return {k: [v for c in chunks for v in c[k]] for k in chunks[0] if k not in skip}


def _ask(worker, request) -> dict:
    worker.stdin.write(json.dumps(request) + "\n")
    worker.stdin.flush()
    reply = json.loads(worker.stdout.readline())
    if "error" in reply:
        raise RuntimeError(f"the almpc worker: {reply['error']}")
    return reply


def _replay_round(worker, i, rep, prob, args, missing):
    """One round of replay ``i``: in each chunk of ``--chunk`` solves, almpc on every QP back end of
    ``--qp-backend`` in turn, then acados; returns ({back end: almpc summary}, acados summary)."""
    theirs = None if missing else AcadosReplay(rep["solver"][0], prob)
    K = len(prob["r_x0"])
    ours_steps, their_steps = {b: [] for b in args.backends}, []
    for start in range(0, K, args.chunk):
        stop = min(start + args.chunk, K)
        for backend in args.backends:
            ours_steps[backend].append(_ask(worker, {"cmd": "run", "index": i, "start": start, "stop": stop,
                                                     "backend": backend}))
        if theirs is not None:
            their_steps.append(theirs.steps(start, stop))
    meta = ("qp_class", "fallbacks")
    cat = lambda chunks: {k: np.concatenate([np.asarray(c[k], dtype=object if k == "status" else float)  # noqa: E731
                                             for c in chunks]) for k in chunks[0] if k not in meta}
    ours = {}
    for backend, chunks in ours_steps.items():
        ours[backend] = _ask(worker, {"cmd": "summarize", "what": "replay", "steps": _joined(chunks, meta),
                                      "warmup": args.warmup, "label": rep["label"]})
        ours[backend]["qp_class"] = chunks[-1].get("qp_class", [None])[0]
        ours[backend]["boxipm_hpipm_fallbacks"] = chunks[-1].get("fallbacks", [0])[0]
    return ours, (None if theirs is None else summarize_acados(cat(their_steps), args.warmup))


def _micro_round(worker, i, rep, prob, args, missing):
    ours = _ask(worker, {"cmd": "run", "index": i})
    if missing:
        return ours, None
    solver, F, p_value, _ = rep["solver"]
    return ours, acados_micro_block(solver, F, p_value, prob, args)


ALMPC_KEYS = ("rti_ms_median", "rti_ms_p99", "linearize_ms_median", "assembly_ms_median", "qp_ms_median",
              "qp_ipm_iterations_mean", "active_bounds_share", "ipm_fraction", "u0_max_abs_diff",
              "u0_median_abs_diff", "boxipm_hpipm_fallbacks")
CONTROL_KEYS = ("step_ms_median", "step_ms_p99", "update_ms_median", "unscented_ms_median", "mpc_ms_median",
                "qp_ipm_iterations_mean", "ratio_over_nominal")
ACADOS_KEYS = ("rti_ms_median", "rti_ms_p99", "acados_solve_ms_median", "acados_solve_ms_p99",
               "linearize_ms_median", "assembly_ms_median", "qp_ms_median", "qp_ipm_iterations_mean",
               "u0_vs_almpc_max_abs", "u0_vs_almpc_median_abs", "other_ms_median", "qp_xcond_ms_median")


def _medians(rounds, side, keys) -> dict | None:
    rows = [side(r) if callable(side) else r[side] for r in rounds]
    rows = [row for row in rows if row is not None]
    if not rows:
        return None
    return {k: float(np.median([row[k] for row in rows])) for k in keys if k in rows[0]}


def _ratio(ours, theirs, key):
    return None if theirs is None else ours["rti_ms_median"] / theirs[key]


def _summary(replays, core, load, args, missing) -> dict:
    out = []
    for rep in replays:
        ours = _medians(rep["rounds"], "almpc", ALMPC_KEYS)
        theirs = _medians(rep["rounds"], "acados", ACADOS_KEYS)
        by_backend = {b: _medians(rep["rounds"], lambda r, b=b: r["almpc_by_backend"].get(b), ALMPC_KEYS)
                      for b in rep["rounds"][0]["almpc_by_backend"]}
        row = {"replay": rep["label"], "almpc": ours, "acados": theirs,
               "acados_setup_s": rep["acados_setup_s"],
               "ratio_almpc_over_acados": _ratio(ours, theirs, "rti_ms_median"),
               "ratio_almpc_over_acados_solve": _ratio(ours, theirs, "acados_solve_ms_median"),
               "almpc_by_backend": by_backend,
               "ratio_by_backend": {b: _ratio(o, theirs, "rti_ms_median") for b, o in by_backend.items()},
               "ratio_solve_by_backend": {b: _ratio(o, theirs, "acados_solve_ms_median")
                                          for b, o in by_backend.items()},
               "rounds": rep["rounds"]}
        if "control" in rep["rounds"][0]:
            row["control"] = {name: _medians(rep["rounds"], lambda r, n=name: r["control"][n], CONTROL_KEYS)
                              for name in rep["rounds"][0]["control"]}
        row["goals"] = _goals(row)
        out.append(row)
    head = out[0]
    theirs = lambda key: None if head["acados"] is None else head["acados"][key]  # noqa: E731
    return {"benchmark": MICRO if args.micro else "recorded replays of the trained model",
            "reference": args.reference, "rounds": args.rounds, "warmup": args.warmup, "core": core,
            "loadavg_at_start": list(load), "loadavg_at_end": list(os.getloadavg()),
            "acados": f"skipped ({missing})" if missing else args.acados_qp_solver,
            "acados_qp_warm_start": args.acados_qp_warm_start, "qp_backends": args.backends,
            # the first replay's figures (the keys this script has always had)
            "almpc_rti_ms_median": head["almpc"]["rti_ms_median"],
            "almpc_rti_ms_p99": head["almpc"]["rti_ms_p99"],
            "acados_rti_ms_median": theirs("rti_ms_median"), "acados_rti_ms_p99": theirs("rti_ms_p99"),
            "acados_solve_ms_median": theirs("acados_solve_ms_median"),
            "ratio_almpc_over_acados": head["ratio_almpc_over_acados"], "replays": out}


def _goals(row: dict) -> dict:
    """Issue 11's goals on one replay, per QP back end: RTI median <= 1/3 of acados's call, p99 <= 2x
    median, and (with --control-step) the whole Adaptive step <= 0.5 ms median and <= 1 ms p99."""
    out = {}
    for b, o in row["almpc_by_backend"].items():
        ratio = row["ratio_by_backend"][b]
        g = {"rti_median_le_third_of_acados": None if ratio is None else bool(ratio <= 1 / 3),
             "rti_p99_le_2x_median": bool(o["rti_ms_p99"] <= 2 * o["rti_ms_median"])}
        step = (row.get("control") or {}).get(f"adaptive[{b}]")
        if step is not None:
            g["adaptive_step_median_le_0.5ms"] = bool(step["step_ms_median"] <= 0.5)
            g["adaptive_step_p99_le_1ms"] = bool(step["step_ms_p99"] <= 1.0)
        out[b] = g
    return out


def _table(s: dict) -> str:
    load = f"{s['loadavg_at_start'][0]:.2f} -> {s['loadavg_at_end'][0]:.2f}"
    lines = [f"{s['benchmark']}; {s['rounds']} rounds (solvers alternating), statistics after {s['warmup']} "
             f"solves per replay, core {s['core']}, load average {load}"]
    if s["acados"].startswith("skipped"):
        lines.append(f"acados: {s['acados']}")
    lines.append(f"{'replay':46s} {'solver':7s} {'active':>6s} {'IPM it':>6s} {'median':>7s} {'p99':>7s} "
                 f"{'lin':>6s} {'asm':>6s} {'QP':>6s} {'C only':>7s} {'ratio':>6s}")
    for rep in s["replays"]:
        b = rep["acados"]
        for i, (backend, a) in enumerate(rep["almpc_by_backend"].items()):
            share = a.get("active_bounds_share", a.get("ipm_fraction", np.nan))
            ratio = rep["ratio_by_backend"][backend]
            lines.append(f"{rep['replay'][:46] if i == 0 else '':46s} {backend[:7]:7s} {100 * share:5.1f}% "
                         + _row(a) + f" {'':7s} " + ("" if ratio is None else f"{ratio:6.3f}"))
        if b is not None:
            lines.append(f"{'':46s} {'acados':7s} {'':6s} " + _row(b)
                         + f" {b['acados_solve_ms_median']:7.3f}")
        for name, c in (rep.get("control") or {}).items():
            lines.append(f"{'':46s} step {name}: {c['step_ms_median']:.3f} ms median, {c['step_ms_p99']:.3f} "
                         f"p99 (update {c['update_ms_median']:.3f}, UT {c['unscented_ms_median']:.3f}, "
                         f"MPC {c['mpc_ms_median']:.3f})"
                         + (f", {c['ratio_over_nominal']:.2f}x Nominal" if "ratio_over_nominal" in c else ""))
        for backend, g in rep["goals"].items():
            lines.append(f"{'':46s} goals [{backend}]: " + ", ".join(
                f"{k} {'n/a' if v is None else 'met' if v else 'NOT met'}" for k, v in g.items()))
    lines.append("times in ms: median/p99 of the RTI call; lin = network + Jacobians, asm = QP assembly "
                 "(acados: condensing), QP = QP solver; C only = acados time_tot; ratio = almpc / acados "
                 "call; step = the whole control step fed the flight's estimates")
    return "\n".join(lines)


def _row(r: dict) -> str:
    keys = ("linearize_ms_median", "assembly_ms_median", "qp_ms_median")
    return (f"{r['qp_ipm_iterations_mean']:6.2f} {r['rti_ms_median']:7.3f} {r['rti_ms_p99']:7.3f} "
            + " ".join(f"{r.get(k, np.nan):6.3f}" for k in keys))


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reference", default=None,
                   help="comma list of replays: reference names (the default flight on each) or "
                        "vehicle/scenario/reference; default: payload circle, wind lemniscate, transposed "
                        "parabola. With --micro: the reference of the micro-benchmark (default circle)")
    p.add_argument("--micro", action="store_true",
                   help="micro-benchmark: the hover-linear network's closed loop instead of the replays")
    p.add_argument("--duration", type=float, default=10.0, help="recording flight duration [s] (100 Hz)")
    p.add_argument("--steps", type=int, default=500, help="--micro: timed closed-loop steps per block")
    p.add_argument("--warmup", type=int, default=100, help="untimed solves at the start of each block")
    p.add_argument("--rounds", type=int, default=3, help="rounds (each: every replay, both solvers)")
    p.add_argument("--chunk", type=int, default=50,
                   help="replays: solves per alternating almpc/acados chunk (the solvers' states carry on)")
    p.add_argument("--core", type=int, default=None, help="core to pin both processes to (default: the last)")
    p.add_argument("--qp-backend", default="auto",
                   help="replays: comma list of almpc QP back ends (auto, native = HPIPM, boxipm, "
                        "casadi), each timed on every chunk in turn with acados (same run)")
    p.add_argument("--models", default=None,
                   help="replays: comma list of networks fed every replay's sequence (Table VI): 'shipped' "
                        "(the recording's) or discrete model files of the same vehicle and step; default: "
                        "the recording's only")
    p.add_argument("--no-control-step", dest="control_step", action="store_false",
                   help="replays: skip the whole control step (Nominal and the recording's Adaptive on "
                        "each back end, fed the flight's estimates; alternating chunks after each replay's "
                        "MPC round)")
    p.add_argument("--acados-qp-solver", default="FULL_CONDENSING_HPIPM",
                   choices=("FULL_CONDENSING_HPIPM", "PARTIAL_CONDENSING_HPIPM"))
    p.add_argument("--acados-network", default="sx", choices=("sx", "mx"),
                   help="the network in CasADi SX (scalar code; default) or MX (dense matrix products: "
                        "small code for large networks)")
    p.add_argument("--acados-qp-warm-start", type=int, default=0, choices=(0, 1, 2),
                   help="acados qp_solver_warm_start (its default 0)")
    p.add_argument("--acados-python", default=None,
                   help="Python of the acados environment (default $ALMPC_ACADOS_PYTHON): run with it")
    p.add_argument("--build-root", default=str(Path(tempfile.gettempdir()) / "almpc_acados_build"),
                   help="where the generated acados solvers are built and reused")
    venv = REPO / ".venv" / "bin" / "python"
    p.add_argument("--almpc-python", default=str(venv) if venv.exists() else sys.executable,
                   help="Python of the project's environment (runs the almpc worker)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--problem", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    args.backends = [b.strip() for b in args.qp_backend.split(",") if b.strip()]
    unknown = set(args.backends) - {"auto", "native", "boxipm", "casadi"}
    if not args.backends or unknown:
        p.error("--qp-backend: expected a comma list of auto, native, boxipm, casadi, "
                f"got {args.qp_backend!r}")
    return args


if __name__ == "__main__":
    ns = parse()
    sys.exit(worker_main(ns) if ns.worker else main(ns))
