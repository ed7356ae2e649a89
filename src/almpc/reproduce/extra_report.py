"""Figures, extra tables and claims of the sections beyond the eight paper experiments: Table IV on
real flights (with the rollout figure), Table VI, faults, soak and the model-learning studies (losses
and data size, the heading frame, the output form).

Figures take a :class:`~almpc.reproduce.sections.SectionResult` and return a matplotlib figure (or
None); ``extra_markdown(name, result)`` gives the markdown shown under a section's table (the
paper's numbers beside ours, the experiments' own goal lines); claims follow
:mod:`almpc.reproduce.claims`.
"""

from __future__ import annotations

import math

import numpy as np

from almpc.reproduce import claims as C


def _plt():
    from almpc.reproduce.report import _plt

    return _plt()


def _result_of(result, key: str):
    """The JSON a custom section kept in its first seed's log (``log[0]["result"][key]``)."""
    if not result.flights or not result.flights[0]:
        return None
    return result.flights[0][0].get("result", {}).get(key)


def _horizons(rows: list[dict], q: str = "v") -> list[str]:
    return [k[len(q) + 6 : -1] for k in rows[0] if k.startswith(f"{q}_rmse_") and k.endswith("s")]


# --- Table IV on real flights --------------------------------------------------------------------------
def fig_real_rmse(result):
    """v and w RMSE per family (and pooled) for the three models, one panel per quantity x horizon."""
    if not result.rows:
        return None
    plt = _plt()
    hs = _horizons(result.rows)
    groups = list(dict.fromkeys(r["reference"] for r in result.rows))
    models = list(dict.fromkeys(r["variant"] for r in result.rows))
    fig, axes = plt.subplots(2, len(hs), figsize=(5 * len(hs), 6.5), squeeze=False)
    by = {(r["reference"], r["variant"]): r for r in result.rows}
    width = 0.8 / len(models)
    for col, h in enumerate(hs):
        for row, (q, unit) in enumerate((("v", "m/s"), ("w", "rad/s"))):
            ax = axes[row][col]
            for k, m in enumerate(models):
                y = [by.get((g, m), {}).get(f"{q}_rmse_{h}s", np.nan) for g in groups]
                ax.bar(np.arange(len(groups)) + k * width, y, width, label=m)
            ax.set_xticks(np.arange(len(groups)) + 0.4 - width / 2, groups, fontsize=7, rotation=25)
            ax.set(ylabel=f"{q} RMSE [{unit}]", yscale="log", title=f"{q} at {h} s (real flights)")
            ax.grid(alpha=0.3, axis="y")
            ax.legend(fontsize=7)
    return fig


def fig_rollouts(result):
    """Rollouts of the learned discrete, continuous and physics models against one real flight:
    logged v and w (black) and each model's back-to-back open-loop predictions."""
    data = _result_of(result, "rollout") if result.flights else None
    if data is None:
        return None
    plt = _plt()
    fig, axes = plt.subplots(6, 1, figsize=(10, 11), sharex=True)
    t = np.asarray(data["t"])
    for block, (q, unit) in enumerate((("v", "m/s"), ("w", "rad/s"))):
        log = np.asarray(data[q])
        for c in range(3):
            ax = axes[3 * block + c]
            ax.plot(t, log[:, c], "k", lw=1.0, label="flight (log)")
            for j, (name, windows) in enumerate(data["models"].items()):
                for n, w in enumerate(windows):
                    ax.plot(
                        w["t"], np.asarray(w[q])[:, c], color=f"C{j}", lw=0.9, label=name if n == 0 else None
                    )
            lo, hi = float(np.min(log[:, c])), float(np.max(log[:, c]))
            pad = 0.5 * (hi - lo) + 1e-3
            ax.set_ylim(lo - pad, hi + pad)  # a diverging model must not flatten the log
            ax.set_ylabel(f"{q}{'xyz'[c]} [{unit}]")
            ax.grid(alpha=0.3)
    axes[0].legend(ncol=4, fontsize=7, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title(
        f"{data['flight']}: open-loop rollouts over {data['horizon_s']:g} s with the logged inputs"
    )
    return fig


def real_markdown(result) -> str:
    from almpc.reproduce.table_iv import TABLE_IV

    lines = [
        "The paper's Table IV (its quadrotor's real flights; v / w RMSE, continuous-time vs discrete-time):",
        "",
        "| trajectory (paper) | v continuous | v discrete | w continuous | w discrete |",
        "|---|---|---|---|---|",
    ]
    for ref, (_, _, vc, vd, wc, wd) in TABLE_IV.items():
        lines.append(
            f"| {ref} | {vc[0]:g} ± {vc[1]:g} | {vd[0]:g} ± {vd[1]:g} | {wc[0]:g} ± {wc[1]:g} | "
            f"{wd[0]:g} ± {wd[1]:g} |"
        )
    meta = _result_of(result, "flights")
    if meta is not None:
        lines += [
            "",
            f"Ours: {meta} NanoBench flight segments (after the loader's cleaning), grouped by "
            "family; `pooled` is every window of every flight.",
        ]
    return "\n".join(lines) + "\n"


def _ratios(rows, horizon: str):
    """Per (family, quantity): discrete / continuous - 1 where both are finite."""
    by = {(r["reference"], r["variant"]): r for r in rows}
    out = {}
    for g in dict.fromkeys(r["reference"] for r in rows):
        if g == "pooled":
            continue
        for q in ("v", "w"):
            a = by.get((g, "discrete"), {}).get(f"{q}_rmse_{horizon}s", math.nan)
            b = by.get((g, "continuous"), {}).get(f"{q}_rmse_{horizon}s", math.nan)
            if math.isfinite(a) and math.isfinite(b) and b > 0:
                out[(g, q)] = a / b - 1
    return out


def claims_real(rows, per_seed):
    s, item, out = "table_iv_real", "Table IV", []
    if not rows:
        return out
    for h in _horizons(rows):
        ratios = _ratios(rows, h)
        wins = sum(v < 0 for v in ratios.values())
        share = wins / len(ratios) if ratios else math.nan
        verdict = (
            C.NA if not ratios else C.MET if share >= 11 / 12 else C.DIFFERENT if share > 0.5 else C.NOT_MET
        )
        out.append(
            C.Claim(
                s,
                item,
                f"discrete below continuous-time, v and w RMSE per trajectory at {h} s (real flights)",
                "11 of 12 cells",
                f"{wins} of {len(ratios)} cells",
                verdict,
            )
        )
        best = min(ratios, key=ratios.get) if ratios else None
        claim = C.relative(s, item, f"discrete vs continuous-time: best improvement at {h} s (up to)", -54,
                           np.asarray([ratios[best]] if best else []))
        if best:
            claim.ours = f"{100 * ratios[best]:+.0f} % ({best[1]}, {best[0]})"
        out.append(claim)
        by = {r["variant"]: r for r in rows if r["reference"] == "pooled"}
        for q in ("v", "w"):
            a = by.get("discrete", {}).get(f"{q}_rmse_{h}s", math.nan)
            b = by.get("physics", {}).get(f"{q}_rmse_{h}s", math.nan)
            holds = None if not (math.isfinite(a) and math.isfinite(b)) else a < b
            out.append(
                C.outcome(
                    s,
                    "Sec. VI-A",
                    f"learned discrete below nominal physics, pooled {q} RMSE at {h} s",
                    "lower (learned beats physics, via [PI-TCN])",
                    holds,
                    "n/a" if holds is None else f"{a:.3g} vs {b:.3g}",
                )
            )
    return out


# --- Table VI ----------------------------------------------------------------------------------------------
def fig_table_vi(result):
    """Model prediction time and the control rate per architecture, ours beside the paper's."""
    from almpc.reproduce.table_vi import TABLE_VI_I7, TABLE_VI_JETSON, arch_name

    if not result.rows:
        return None
    plt = _plt()
    archs = [r["variant"] for r in result.rows]
    x = np.arange(len(archs))
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 3.8))
    paper = {arch_name(k): v for k, v in TABLE_VI_I7.items()}
    jetson = {arch_name(k): v for k, v in TABLE_VI_JETSON.items()}
    a0.errorbar(
        x,
        [r["model_prediction_ms"] for r in result.rows],
        yerr=[r.get("model_prediction_ms_std", 0) for r in result.rows],
        fmt="o-",
        label="ours",
    )
    a0.plot(x, [paper.get(a, (np.nan,))[0] for a in archs], "s--", label="paper, i7-9750H")
    a0.plot(x, [jetson.get(a, (np.nan,))[0] for a in archs], "^--", label="paper, Jetson NX")
    a0.set(ylabel="model prediction [ms]", yscale="log", title="one network step")
    a1.errorbar(
        x,
        [r["control_rate_hz"] for r in result.rows],
        yerr=[r.get("control_rate_hz_std", 0) for r in result.rows],
        fmt="o-",
        label="ours: Adaptive step",
    )
    a1.plot(x, [paper.get(a, (0, 0, np.nan))[2] for a in archs], "s--", label="paper, i7 (MPC column)")
    a1.plot(x, [jetson.get(a, (0, 0, np.nan))[2] for a in archs], "^--", label="paper, Jetson (MPC column)")
    a1.axhline(100.0, color="k", lw=0.8, ls=":", label="100 Hz")
    a1.set(ylabel="rate [Hz]", yscale="log", title="control rate")
    for ax in (a0, a1):
        ax.set_xticks(x, archs, fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return fig


def table_vi_markdown(result) -> str:
    from almpc.reproduce.table_vi import PAPER_FORM, TABLE_VI_I7, TABLE_VI_JETSON, arch_name

    lines = [
        "The paper's Table VI (as printed, [ms]; the MPC column falls as the network grows):",
        "",
        "| architecture | i7 prediction | i7 update | i7 MPC | Jetson prediction | Jetson update "
        "| Jetson MPC |",
        "|---|---|---|---|---|---|---|",
    ]
    for k, (p, u, m) in TABLE_VI_I7.items():
        jp, ju, jm = TABLE_VI_JETSON[k]
        lines.append(f"| {arch_name(k)} | {p:g} | {u:g} | {m:g} | {jp:g} | {ju:g} | {jm:g} |")
    form = _result_of(result, "paper_form")
    lines.append("")
    if not form or not form.get("available"):
        reason = (form or {}).get("reason", "not run")
        lines.append(
            f"Paper-form Table VI benchmark (`{PAPER_FORM}`): not available ({reason}); the rows above "
            "are the control-step timing of `almpc bench control`."
        )
    else:
        rows = form["rows"]
        keys = list(dict.fromkeys(k for r in rows for k in r))
        lines += [
            f"Paper-form Table VI benchmark (`{PAPER_FORM}`):",
            "",
            "| " + " | ".join(keys) + " |",
            "|" + "---|" * len(keys),
        ]
        lines += ["| " + " | ".join(_cell(r.get(k, "")) for k in keys) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _cell(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def claims_table_vi(rows, per_seed):
    from almpc.reproduce.table_vi import REAL_TIME_HZ

    s, item = "table_vi", "Table VI"
    if not rows:
        return []
    pred = [r["model_prediction_ms"] for r in rows]
    rate = [r["control_rate_hz"] for r in rows]
    # the paper's trend from its smallest to its largest network (the cells between are within the
    # noise of a shared machine); the whole sequence is shown
    grows, falls = pred[-1] > pred[0], rate[-1] < rate[0]
    first = rows[0]
    return [
        C.outcome(
            s,
            item,
            "model prediction: the largest network slower than the smallest",
            "0.004 -> 0.017 ms (i7)",
            grows,
            " -> ".join(f"{v:.3g}" for v in pred) + " ms",
        ),
        C.outcome(
            s,
            item,
            "control rate: lower with the largest network than the smallest",
            "284 -> 75 (i7)",
            falls,
            " -> ".join(f"{v:.0f}" for v in rate) + " Hz",
        ),
        C.outcome(
            s,
            item,
            f"{first['variant']}: real-time control (~{REAL_TIME_HZ:g} Hz)",
            "284 (i7)",
            first["control_rate_hz"] >= REAL_TIME_HZ,
            f"{first['control_rate_hz']:.0f} Hz",
        ),
    ]


# --- faults ----------------------------------------------------------------------------------------------
def fig_faults(result):
    """Fault x controller grid per reference: green = recovered (fraction of seeds), red = crashed."""
    if not result.rows:
        return None
    plt = _plt()
    refs = list(dict.fromkeys(r["reference"] for r in result.rows))
    faults = list(dict.fromkeys(r["variant"] for r in result.rows))
    ctrls = list(dict.fromkeys(r["controller"] for r in result.rows))
    fig, axes = plt.subplots(
        1, len(refs), figsize=(1.3 * len(ctrls) * len(refs) + 2, 0.45 * len(faults) + 2), squeeze=False
    )
    for ax, ref in zip(axes[0], refs, strict=True):
        grid = np.full((len(faults), len(ctrls)), np.nan)
        for r in (r for r in result.rows if r["reference"] == ref):
            i, j = faults.index(r["variant"]), ctrls.index(r["controller"])
            grid[i, j] = -1.0 if r["crashed"] else r["recovered"]
            text = f"crash {r['crashed']}/{r['seeds']}" if r["crashed"] else f"{r['max_deviation_m']:.2f} m"
            ax.text(j, i, text, ha="center", va="center", fontsize=7)
        ax.imshow(grid, cmap="RdYlGn", vmin=-1, vmax=1, aspect="auto")
        ax.set_xticks(range(len(ctrls)), ctrls, fontsize=7, rotation=25)
        ax.set_yticks(range(len(faults)), faults, fontsize=7)
        ax.set_title(f"{ref}: recovered (green), crashed (red); max deviation", fontsize=9)
    return fig


def faults_markdown(result) -> str:
    from almpc.experiments.faults import faults_table

    return faults_table(result.rows) if result.rows else ""


def claims_faults(rows, per_seed):
    from almpc.flight.faults import ESTIMATE_FAULTS

    s, item = "faults", "issue 10 (project goal)"
    est = [r for r in rows if r["variant"].split(":")[0] in ESTIMATE_FAULTS]
    out = []
    if est:
        crashed = [f"{r['variant']}/{r['controller']}" for r in est if r["crashed"]]
        out.append(
            C.outcome(
                s,
                item,
                "every controller flies through the estimate faults (no crash)",
                "no crash",
                not crashed,
                f"{len(crashed)} of {len(est)} cells crashed"
                + (f": {', '.join(crashed)}" if crashed else ""),
            )
        )
    finite = [r for r in rows if r["learner_nonfinite"]]
    out.append(
        C.outcome(
            s,
            item,
            "the learner stays finite under every fault",
            "finite",
            not finite,
            f"{len(finite)} of {len(rows)} cells non-finite",
        )
    )
    return out


# --- soak --------------------------------------------------------------------------------------------------
def fig_soak(result):
    """Step time (median, p99), memory and position RMSE per simulated minute (mean over seeds)."""
    if not result.rows:
        return None
    plt = _plt()
    m = np.arange(1, len(result.rows) + 1)
    fig, ax = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True)
    ax[0].plot(m, [r["step_ms_median"] for r in result.rows], "o-", label="median")
    ax[0].plot(m, [r["step_ms_p99"] for r in result.rows], "s--", label="p99")
    ax[0].plot(m, [r.get("step_cpu_ms_median", np.nan) for r in result.rows], "^-", label="CPU median")
    ax[0].set_ylabel("control step [ms]")
    ax[0].legend(fontsize=8)
    ax[1].plot(m, [r["rss_mb"] for r in result.rows], "o-")
    ax[1].set_ylabel("worker RSS [MB]")
    ax[2].plot(m, [r["position_rmse_m"] for r in result.rows], "o-")
    ax[2].set(ylabel="position RMSE [m]", xlabel="statistics period (minute)")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].set_title("soak: Adaptive on the warped ellipse, a random fault every ~20 s")
    return fig


def soak_markdown(result) -> str:
    from almpc.experiments.soak import soak_summary

    return soak_summary(result.rows) if result.rows else ""


def claims_soak(rows, per_seed):
    from almpc.experiments.soak import FLAT_MEMORY_MB_PER_MIN, FLAT_TIME_GROWTH, soak_goals

    s, item, out = "soak", "issue 10 (project goal)", []
    for seed_rows in per_seed:
        g = soak_goals(seed_rows)
        seed = len(out) // 4
        out += [
            C.outcome(
                s,
                item,
                f"seed {seed}: no crash",
                "no crash",
                not g["crashed"],
                "crashed" if g["crashed"] else "completed",
            ),
            C.outcome(
                s,
                item,
                f"seed {seed}: learner finite throughout",
                "finite",
                g["learner_finite"],
                "finite" if g["learner_finite"] else "non-finite",
            ),
            C.outcome(
                s,
                item,
                f"seed {seed}: flat step time ({g['time_clock']} time per step, median growth "
                f"< {100 * FLAT_TIME_GROWTH:.0f} %)",
                "flat",
                g["time_flat"],
                f"{100 * g['step_time_growth']:+.1f} % (wall {100 * g['step_wall_time_growth']:+.1f} %)",
            ),
            C.outcome(
                s,
                item,
                f"seed {seed}: flat memory (< {FLAT_MEMORY_MB_PER_MIN:g} MB per period)",
                "flat",
                g["memory_flat"],
                f"{g['memory_mb_per_min']:+.2f} MB",
            ),
        ]
    return out


# --- the model-learning study --------------------------------------------------------------------------
def fig_study(result):
    """v and w RMSE per held-out family and variant at each horizon (mean ± std over seeds)."""
    if not result.rows:
        return None
    plt = _plt()
    hs = _horizons(result.rows)
    fams = list(dict.fromkeys(r["reference"] for r in result.rows))
    variants = list(dict.fromkeys(r["variant"] for r in result.rows))
    by = {(r["reference"], r["variant"]): r for r in result.rows}
    fig, axes = plt.subplots(2, len(hs), figsize=(5 * len(hs), 6.5), squeeze=False)
    width = 0.8 / len(variants)
    for col, h in enumerate(hs):
        for row, (q, unit) in enumerate((("v", "m/s"), ("w", "rad/s"))):
            ax = axes[row][col]
            for k, v in enumerate(variants):
                key = f"{q}_rmse_{h}s"
                y = [by.get((f, v), {}).get(key, np.nan) for f in fams]
                e = [by.get((f, v), {}).get(f"{key}_std", np.nan) for f in fams]
                ax.bar(np.arange(len(fams)) + k * width, y, width, yerr=e, label=v)
            ax.set_xticks(np.arange(len(fams)) + 0.4 - width / 2, fams, fontsize=8)
            ax.set(ylabel=f"{q} RMSE [{unit}]", title=f"held-out family, {q} at {h} s")
            ax.grid(alpha=0.3, axis="y")
            ax.legend(fontsize=7)
    return fig


STUDY_DOCS = {("cauchy_c1", "v"): -13, ("cauchy_c1", "w"): -16}  # docs/beyond_paper.md, 0.5 s, 3 seeds


def claims_study(rows, per_seed):
    """Cauchy vs MSE at 0.5 s, mean over the held-out families (docs/beyond_paper.md: v -13 %, w -16 %)."""
    s, item, out = "study", "docs/beyond_paper.md", []
    for (variant, q), pct in STUDY_DOCS.items():
        key = f"{q}_rmse_0.5s"
        values = []
        for seed_rows in per_seed:
            by = {(r["reference"], r["variant"]): r for r in seed_rows}
            fams = [f for (f, v) in by if v == "mse" and (f, variant) in by]
            a = [by[(f, variant)].get(key, math.nan) for f in fams]
            b = [by[(f, "mse")].get(key, math.nan) for f in fams]
            if fams and all(math.isfinite(x) for x in a + b):
                values.append(np.mean(a) / np.mean(b) - 1)
        if values or any(r["variant"] == variant for r in rows):
            out.append(
                C.relative(
                    s,
                    item,
                    f"{variant} vs mse: {q} RMSE at 0.5 s, mean over held-out families",
                    pct,
                    np.asarray(values, float),
                )
            )
    return out


# --- the heading frame, leave one family out -------------------------------------------------------------
# docs/beyond_paper.md, "Heading frame on real data": 300 epochs, patience 30, seed 0, Cauchy loss (c = 1),
# dt 0.01 s; pooled RMSE at 0.5 s on the held-out family: (v world, v heading, w world, w heading)
HEADING_DOCS_05 = {
    "circle": (0.0800, 0.0774, 0.2664, 0.2656),
    "figure_eight": (0.1494, 0.1447, 0.3248, 0.3191),
    "helix": (0.0802, 0.0776, 0.2529, 0.2527),
    "linear_ramp": (0.0608, 0.0619, 0.1632, 0.1634),
    "oval": (0.0925, 0.0908, 0.2598, 0.2588),
    "trefoil": (0.1379, 0.1111, 0.2786, 0.2654),
}
HEADING_DOCS_MEAN_05 = {"v": -6.2, "w": -1.3}  # mean over the six families, heading / world - 1 [%]
HEADING_TIE = 0.02  # "beats or ties": heading / world - 1 <= 2 % (the docs' decision rule)
HEADING_RULES = (
    "Verdicts, fixed before the run (docs/reproduce.md): per quantity at 0.5 s, heading beats or ties "
    "(within 2 %) world on every (held-out family, seed) pair: **met** (docs: 6/6); on at least 2/3 of "
    "them (the docs' shipping rule: 4 of 6): **different**; fewer: **not met**. The change of the mean "
    "over families (heading / world - 1, per seed): **met** with the docs' sign and at least half its "
    "size (v -6.2 %, w -1.3 %), **different** with the sign but smaller, **not met** with the other sign."
)


def _heading_changes(per_seed, horizon: str, q: str) -> tuple[list[float], list[float]]:
    """Per (family, seed): heading / world - 1; per seed: mean(heading) / mean(world) - 1 over the
    families where both are finite."""
    pairs, means = [], []
    key = f"{q}_rmse_{horizon}s"
    for rows in per_seed:
        by = {(r["reference"], r["variant"]): r.get(key, math.nan) for r in rows}
        fams = [f for (f, v) in by if v == "world" and math.isfinite(by[(f, "world")])
                and math.isfinite(by.get((f, "heading"), math.nan)) and by[(f, "world")] > 0]
        pairs += [by[(f, "heading")] / by[(f, "world")] - 1 for f in fams]
        if fams:
            heading, world = (np.mean([by[(f, v)] for f in fams]) for v in ("heading", "world"))
            means.append(heading / world - 1)
    return pairs, means


def claims_heading(rows, per_seed):
    """Heading vs world at 0.5 s (:data:`HEADING_RULES`): ties-or-better per (family, seed) pair and
    the change of the mean over families, v and w."""
    s, item, out = "study_heading", "docs/beyond_paper.md", []
    if not any(k == "v_rmse_0.5s" for r in rows for k in r):
        return out
    for q in ("v", "w"):
        pairs, _ = _heading_changes(per_seed, "0.5", q)
        wins = sum(c <= HEADING_TIE for c in pairs)
        share = wins / len(pairs) if pairs else math.nan
        verdict = C.NA if not pairs else C.MET if wins == len(pairs) else C.DIFFERENT if share >= 2 / 3 \
            else C.NOT_MET
        out.append(C.Claim(s, item, f"heading beats or ties (within 2 %) world, {q} RMSE at 0.5 s, per "
                           "held-out family and seed", "6/6 (300 epochs, seed 0)",
                           f"{wins}/{len(pairs)}", verdict))
    for q in ("v", "w"):
        _, means = _heading_changes(per_seed, "0.5", q)
        out.append(C.relative(s, item, f"heading vs world: {q} RMSE at 0.5 s, mean over held-out families",
                              HEADING_DOCS_MEAN_05[q], np.asarray(means, float)))
        out[-1].paper = f"{HEADING_DOCS_MEAN_05[q]:+.1f} %"
    return out


def fig_heading(result):
    """heading / world - 1 per held-out family (mean over seeds, each seed a dot), v and w per
    horizon; the 2 % tie band shaded; the docs' 0.5 s changes as crosses."""
    if not result.rows:
        return None
    plt = _plt()
    hs = _horizons(result.rows)
    fams = list(dict.fromkeys(r["reference"] for r in result.rows))
    fig, axes = plt.subplots(2, len(hs), figsize=(4.5 * len(hs), 6.5), squeeze=False)
    for col, h in enumerate(hs):
        for row, q in enumerate(("v", "w")):
            ax = axes[row][col]
            for seed_rows in result.per_seed:
                by = {(r["reference"], r["variant"]): r.get(f"{q}_rmse_{h}s", np.nan) for r in seed_rows}
                y = [100 * (by.get((f, "heading"), np.nan) / by.get((f, "world"), np.nan) - 1) for f in fams]
                ax.plot(np.arange(len(fams)), y, "o", color="C0", alpha=0.6)
            by = {(r["reference"], r["variant"]): r.get(f"{q}_rmse_{h}s", np.nan) for r in result.rows}
            mean = [100 * (by.get((f, "heading"), np.nan) / by.get((f, "world"), np.nan) - 1) for f in fams]
            ax.bar(np.arange(len(fams)), mean, 0.6, color="C0", alpha=0.4, label="ours (mean over seeds)")
            if float(h) == 0.5:
                j = 0 if q == "v" else 2
                docs = [100 * (HEADING_DOCS_05[f][j + 1] / HEADING_DOCS_05[f][j] - 1) if f in HEADING_DOCS_05
                        else np.nan for f in fams]
                ax.plot(np.arange(len(fams)), docs, "x", color="k", ms=8, label="docs/beyond_paper.md")
            ax.axhspan(-100, 100 * HEADING_TIE, color="C2", alpha=0.08)
            ax.axhline(100 * HEADING_TIE, color="C2", lw=0.8, ls="--", label="tie band (+2 %)")
            ax.axhline(0, color="k", lw=0.6)
            lim = np.nanmax(np.abs(np.concatenate([mean, [5.0]]))) * 1.3
            ax.set_ylim(-lim, lim)
            ax.set_xticks(np.arange(len(fams)), fams, fontsize=7, rotation=25)
            ax.set(ylabel=f"{q} RMSE: heading / world - 1 [%]", title=f"held-out family, {q} at {h} s")
            ax.grid(alpha=0.3, axis="y")
            ax.legend(fontsize=7)
    return fig


def heading_markdown(result) -> str:
    lines = [HEADING_RULES, "",
             "At 0.5 s, heading / world - 1 per held-out family: docs/beyond_paper.md (300 epochs, patience "
             "30, seed 0) beside ours (mean over seeds):", "",
             "| held-out family | v docs | v ours | w docs | w ours |", "|---|---|---|---|---|"]
    by = {(r["reference"], r["variant"]): r for r in result.rows}
    for fam in dict.fromkeys(r["reference"] for r in result.rows):
        cells = []
        for j, q in ((0, "v"), (2, "w")):
            d = HEADING_DOCS_05.get(fam)
            cells.append("-" if d is None else f"{100 * (d[j + 1] / d[j] - 1):+.1f} %")
            a = by.get((fam, "heading"), {}).get(f"{q}_rmse_0.5s", math.nan)
            b = by.get((fam, "world"), {}).get(f"{q}_rmse_0.5s", math.nan)
            ok = math.isfinite(a) and math.isfinite(b) and b > 0
            cells.append(f"{100 * (a / b - 1):+.1f} %" if ok else "-")
        lines.append(f"| {fam} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# --- the output form (residual, direct, continuous-time) -------------------------------------------------
# docs/models.md, "Residual or direct output, discrete or continuous: measured": NanoBench, dt 0.01 s, 100
# epochs max, patience 30, seed 0; 0.5 s open-loop rollout on the validation flights, (p, v, attitude)
# as RMS error norms [m, m/s, deg] (the ratios below do not depend on norm vs component RMSE)
OUTPUT_FORM_DOCS_05 = {
    "discrete_residual": (0.06311, 0.2859, 5.441),
    "discrete_direct": (0.1326, 0.5462, 7.35),
    "continuous": (0.0729, 0.3542, 9.462),
}
OUTPUT_FORM_QUANTITIES = (("p", "p_rmse_0.5s", "position"), ("v", "v_rmse_0.5s", "velocity"),
                          ("att", "att_deg_0.5s", "attitude"))
OUTPUT_FORM_RULES = (
    "Verdicts, fixed before the run (docs/reproduce.md): each change at 0.5 s (per seed, then mean ± "
    "std) is **met** with the docs' sign and at least half its size, **different** with the sign but "
    "smaller, **not met** with the other sign (docs/models.md: residual vs direct p -52 %, v -48 %, "
    "attitude -26 %; residual vs continuous p -13 %, v -19 %, attitude -43 %)."
)


def _docs_pct(a: str, b: str, j: int) -> float:
    return 100 * (OUTPUT_FORM_DOCS_05[a][j] / OUTPUT_FORM_DOCS_05[b][j] - 1)


def claims_output_form(rows, per_seed):
    """The residual model against the direct one and against the continuous-time baseline: the change
    of the 0.5 s rollout error in p, v and attitude (:data:`OUTPUT_FORM_RULES`)."""
    s, item, out = "study_output_form", "docs/models.md", []
    for other in ("discrete_direct", "continuous"):
        for j, (_, key, label) in enumerate(OUTPUT_FORM_QUANTITIES):
            values = []
            for seed_rows in per_seed:
                by = {r["variant"]: r.get(key, math.nan) for r in seed_rows}
                a, b = by.get("discrete_residual", math.nan), by.get(other, math.nan)
                if math.isfinite(a) and math.isfinite(b) and b > 0:
                    values.append(a / b - 1)
            if not values and not any(r["variant"] == other for r in rows):
                continue
            pct = _docs_pct("discrete_residual", other, j)
            claim = C.relative(s, item, f"residual vs {other}: {label} RMSE of 0.5 s rollouts", pct,
                               np.asarray(values, float))
            d = OUTPUT_FORM_DOCS_05
            claim.paper = f"{d['discrete_residual'][j]:.3g} vs {d[other][j]:.3g} ({pct:+.0f} %)"
            out.append(claim)
    return out


def fig_output_form(result):
    """One-step, 0.1 s and 0.5 s errors per variant (mean ± std over seeds): position, velocity,
    attitude; the docs' 0.5 s values (RMS error norms / sqrt 3 for p and v) as crosses."""
    if not result.rows:
        return None
    plt = _plt()
    hs = [k[len("p_rmse_"):-1] for k in result.rows[0] if k.startswith("p_rmse_") and k.endswith("s")]
    steps = ["1 step", *[f"{h} s" for h in hs]]
    keys = {"p": [None, *[f"p_rmse_{h}s" for h in hs]],
            "v": ["one_step_v_rmse", *[f"v_rmse_{h}s" for h in hs]],
            "att": ["one_step_att_deg", *[f"att_deg_{h}s" for h in hs]]}
    units = {"p": "position RMSE [m]", "v": "velocity RMSE [m/s]", "att": "attitude RMSE [deg]"}
    variants = [r["variant"] for r in result.rows]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    width = 0.8 / len(variants)
    for ax, (j, q) in zip(axes, enumerate(("p", "v", "att")), strict=True):
        for k, r in enumerate(result.rows):
            y = [r.get(key, np.nan) if key else np.nan for key in keys[q]]
            e = [r.get(f"{key}_std", np.nan) if key else np.nan for key in keys[q]]
            ax.bar(np.arange(len(steps)) + k * width, y, width, yerr=e, label=r["variant"], color=f"C{k}")
            d = OUTPUT_FORM_DOCS_05.get(r["variant"])
            if d is not None and "0.5" in hs:
                scale = 1.0 if q == "att" else 1 / math.sqrt(3)
                ax.plot(len(steps) - 1 + k * width, d[j] * scale, "x", color="k", ms=8,
                        label="docs/models.md (0.5 s)" if k == 0 else None)
        ax.set_xticks(np.arange(len(steps)) + 0.4 - width / 2, steps)
        ax.set(ylabel=units[q], yscale="log", title=f"{q}: validation flights")
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=7)
    return fig


def output_form_markdown(result) -> str:
    lines = [OUTPUT_FORM_RULES, ""]
    by = {r["variant"]: r for r in result.rows}
    if "discrete_residual" in by:
        lines += ["Change of the 0.5 s rollout error, residual vs the other form: docs/models.md (one seed) "
                  "beside ours (mean over seeds):", "",
                  "| against | p docs | p ours | v docs | v ours | attitude docs | attitude ours |",
                  "|---|---|---|---|---|---|---|"]
        for other in ("discrete_direct", "continuous"):
            if other not in by:
                continue
            cells = []
            for j, (_, key, _) in enumerate(OUTPUT_FORM_QUANTITIES):
                a, b = by["discrete_residual"].get(key, math.nan), by[other].get(key, math.nan)
                ours = f"{100 * (a / b - 1):+.0f} %" if math.isfinite(a) and math.isfinite(b) and b else "-"
                cells += [f"{_docs_pct('discrete_residual', other, j):+.0f} %", ours]
            lines.append(f"| {other} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


FIGURES = {
    "table_iv_real": (fig_real_rmse, fig_rollouts),
    "table_vi": (fig_table_vi,),
    "faults": (fig_faults,),
    "soak": (fig_soak,),
    "study": (fig_study,),
    "study_heading": (fig_heading, fig_study),
    "study_output_form": (fig_output_form,),
}
EXTRA = {
    "table_iv_real": real_markdown,
    "table_vi": table_vi_markdown,
    "faults": faults_markdown,
    "soak": soak_markdown,
    "study_heading": heading_markdown,
    "study_output_form": output_form_markdown,
}
CLAIMS = {
    "table_iv_real": claims_real,
    "table_vi": claims_table_vi,
    "faults": claims_faults,
    "soak": claims_soak,
    "study": claims_study,
    "study_heading": claims_heading,
    "study_output_form": claims_output_form,
}
