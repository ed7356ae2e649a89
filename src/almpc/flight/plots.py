"""Plots of flights (matplotlib, Agg backend: no display needed).

Every plot survives a crashed flight: values are drawn only where finite, and each axis is
limited to a band around the reference (a diverged state that reaches 1e30 m would otherwise
overflow the renderer); the title says how the flight ended.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from almpc.flight.record import failure_counts

# How far beyond the reference's own range an axis may show [same unit as the data].
_MARGIN = {"position": 3.0, "attitude": 180.0, "error": 5.0}


def euler_zyx(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw [rad] (Z-Y-X, body-to-world) of quaternions ``(T, 4)`` [w, x, y, z]."""
    q = np.asarray(q, float)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = (q / np.where(norm > 0, norm, np.nan)).T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def _finite(a: np.ndarray) -> np.ndarray:
    a = np.array(a, float)
    a[~np.isfinite(a)] = np.nan
    return a


def _limit(ax, data: np.ndarray, reference: np.ndarray, margin: float) -> None:
    """Fit the axis to ``data`` and ``reference``, but never beyond ``margin`` around the
    reference's range (a diverged flight would squash everything else, or overflow)."""
    ref = reference[np.isfinite(reference)]
    lo, hi = (float(ref.min()), float(ref.max())) if ref.size else (0.0, 0.0)
    both = np.concatenate([ref, data[np.isfinite(data)]])
    d_lo, d_hi = (float(both.min()), float(both.max())) if both.size else (lo, hi)
    pad = 0.05 * max(d_hi - d_lo, 1e-3)
    ax.set_ylim(max(d_lo - pad, lo - margin), min(d_hi + pad, hi + margin))


def _title(record) -> str:
    end = {
        "completed": "",
        "crashed": f" - CRASHED at {record.crash_time_s:.2f} s ({record.crash_reason})"
        if record.crash_time_s is not None
        else " - CRASHED",
        "interrupted": " - INTERRUPTED",
        "failed": f" - FAILED ({record.error})",
    }[record.status]
    failures = failure_counts(record.counters)
    counts = ("; " + ", ".join(f"{k} {v}" for k, v in sorted(failures.items()))) if failures else ""
    rmse = record.position_rmse_m
    return (
        f"{record.controller} / {record.scenario} / {record.reference}: RMSE "
        f"{rmse:.3g} m over {record.duration_s:.2f} s{end}{counts}"
    )


def plot_flight(record, path: str | os.PathLike) -> Path:
    """PNG of one :class:`~almpc.flight.record.FlightRecord`: position vs reference, attitude vs
    reference, position error with the estimate-guard events, forward error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = record.t
    x, r = _finite(record.x_true), _finite(record.x_des)
    fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
    colors = ("tab:red", "tab:green", "tab:blue")
    for i, axis in enumerate("xyz"):
        axes[0].plot(t, x[:, i], color=colors[i], label=axis)
        axes[0].plot(t, r[:, i], color=colors[i], linestyle="--", label=f"{axis} ref")
    axes[0].set_ylabel("position [m]")
    _limit(axes[0], x[:, 0:3], r[:, 0:3], _MARGIN["position"])
    att, att_ref = np.degrees(euler_zyx(x[:, 6:10])), np.degrees(euler_zyx(r[:, 6:10]))
    for i, angle in enumerate(("roll", "pitch", "yaw")):
        axes[1].plot(t, att[:, i], color=colors[i], label=angle)
        axes[1].plot(t, att_ref[:, i], color=colors[i], linestyle="--", label=f"{angle} ref")
    axes[1].set_ylabel("attitude (Z-Y-X) [deg]")
    _limit(axes[1], att, np.zeros(1), _MARGIN["attitude"])
    err = x[:, 0:3] - r[:, 0:3]
    for i, axis in enumerate("xyz"):
        axes[2].plot(t, err[:, i], color=colors[i], linewidth=0.8, label=f"e_{axis}")
    axes[2].plot(t, np.linalg.norm(err, axis=1), color="black", label="|e|")
    rejected = np.flatnonzero(np.asarray(record.estimate_status) == 2)
    if rejected.size:
        axes[2].plot(t[rejected], np.zeros(rejected.size), "kx", label="estimate rejected")
    axes[2].set_ylabel("position error [m]")
    _limit(axes[2], np.concatenate([err.ravel(), np.linalg.norm(err, axis=1)]), np.zeros(1), _MARGIN["error"])
    fe = _finite(record.forward_error)
    if np.any(fe > 0):
        axes[3].semilogy(t, np.where(fe > 0, fe, np.nan), color="tab:purple", label="forward error")
    ok = record.extras.get("mpc_ok")
    if ok is not None and len(ok) == len(t):
        failed = np.flatnonzero(np.asarray(ok) == 0)
        if failed.size:
            axes[3].plot(
                t[failed],
                np.full(failed.size, np.nanmax(fe) if np.any(np.isfinite(fe)) else 1.0),
                "r|",
                label="MPC solve failed",
            )
    axes[3].set_ylabel("learner forward error")
    axes[3].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", ncol=6, fontsize=8)
    axes[0].set_title(_title(record), fontsize=9)
    return _save(fig, path, dpi=110)


def plot_diagnostics(records: list, path, *, saturation: float | None = None) -> Path:
    """PNG comparing flights: position error, forward error per tangent block (p, v, theta, w),
    last-layer change ``||theta - theta_0||``, QP iterations, commanded thrusts (with the
    ``saturation`` line [N])."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(4, 2, figsize=(12, 11), sharex=True)
    blocks = {
        "p [m]": slice(0, 3),
        "v [m/s]": slice(3, 6),
        "theta [rad]": slice(6, 9),
        "w [rad/s]": slice(9, 12),
    }
    for r in records:
        label = f"{r.controller}/{r.scenario}"
        axes[0, 0].plot(r.t, _finite(r.position_error), label=label)
        fe = r.extras.get("forward_error_tangent")
        block_axes = (axes[0, 1], axes[1, 0], axes[1, 1], axes[2, 0])
        for ax, (name, s) in zip(block_axes, blocks.items(), strict=True):
            if fe is not None and fe.size:
                ax.semilogy(r.t, _finite(np.linalg.norm(fe[:, s], axis=1)), label=label)
            ax.set_ylabel(f"|forward error| {name}")
        for key, ax, ylabel in (
            ("last_layer_change", axes[2, 1], "||theta - theta_0||"),
            ("qp_iterations", axes[3, 0], "QP iterations"),
        ):
            if key in r.extras and r.extras[key].size:
                ax.plot(r.t, _finite(r.extras[key]), label=label)
            ax.set_ylabel(ylabel)
        u = _finite(r.u_cmd)
        axes[3, 1].plot(r.t, np.nanmax(u, axis=1) if u.size else u, label=f"{label} max")
        axes[3, 1].plot(
            r.t, np.nanmin(u, axis=1) if u.size else u, "--", color=axes[3, 1].lines[-1].get_color()
        )
    if saturation is not None:
        axes[3, 1].axhline(saturation, color="k", lw=0.8)
    axes[0, 0].set_ylabel("|p - p_des| [m]")
    errors = np.concatenate([_finite(r.position_error) for r in records]) if records else np.zeros(1)
    _limit(axes[0, 0], errors, np.zeros(1), _MARGIN["error"])
    axes[3, 1].set_ylabel("commanded rotor thrust [N]")
    axes[0, 0].legend(fontsize=7)
    for ax in axes[3]:
        ax.set_xlabel("t [s]")
    return _save(fig, path, dpi=80)


def _save(fig, path, *, dpi: int) -> Path:
    import matplotlib.pyplot as plt

    path = Path(path).with_suffix(".png")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
