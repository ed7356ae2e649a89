"""``almpc experiment epistemic``: the uncertainty-aware cost with the learner's posterior
(aleatoric + epistemic, :mod:`almpc.uncertainty.epistemic`) against the paper's aleatoric-only form,
each against its own constant-weight control (Table V's control run), on the six test trajectories
and the paper's three disturbance scenarios.

Variants (:data:`EPISTEMIC_VARIANTS`), all with the same online learner (``cfg.options["learner"]``,
else ``cfg.learner`` (``--learner``), else :data:`DEFAULT_LEARNER` ``rls``, the one measured in
docs/active_learning.md; it must have a posterior: ``rls`` or ``kalman``): Static; Static+UA and
Adaptive, each aleatoric-only and aleatoric+epistemic. After every UA flight its control flies: the
same controller without uncertainty awareness (Static for Static+UA, Static+OL for Adaptive) with
``fixed_state_weights`` = the time-mean of that flight's weights (same seed, same case; row
``<variant>_fixed_weights``; of the part flown if the UA flight crashed). So a UA variant that beats
its control gains from the *time variation* of its weights, not from a different constant weighting.
"""

from __future__ import annotations

from almpc.trajectories import TEST_TRAJECTORIES

EPISTEMIC_VARIANTS = (
    ("static", "static", {}),
    ("static_ua", "static_ua", {}),
    ("static_ua_epistemic", "static_ua", {"epistemic": True}),
    ("adaptive", "adaptive", {}),
    ("adaptive_epistemic", "adaptive", {"epistemic": True}),
)
# the controller of a UA variant's constant-weight control: the same one without UA
CONTROL_OF = {"static_ua": "static", "adaptive": "static_ol"}
# (case label, scenario, reference, duration [s] or None: one loop, hover altitude [m])
DISTURBANCE_CASES = (
    ("payload", "payload", "circle", 20.0, None),
    ("mixed_props", "mixed_props", "hover", 20.0, 0.5),
    ("wind", "wind_gust", "hover", 20.0, 0.5),
)
DEFAULT_LEARNER = "rls"


def epistemic_cases(cfg, loops: int = 1) -> list[tuple]:
    """Every ``(case, scenario, reference, duration, altitude)``: the six test trajectories (default
    scenario, ramp + ``loops`` loops) and :data:`DISTURBANCE_CASES` (``cfg.duration`` overrides all)."""
    from almpc.experiments.paper import _loop_duration

    cases = [(r, "default", r, cfg.duration or _loop_duration(r, loops), None) for r in TEST_TRAJECTORIES]
    cases += [(c, s, r, cfg.duration or d, a) for c, s, r, d, a in DISTURBANCE_CASES]
    return cases


def run_epistemic(cfg, cases: tuple | None = None) -> list[dict]:
    """One seed: every case x :data:`EPISTEMIC_VARIANTS` (and each UA variant's control); ``cases``:
    a subset of the case labels (default all). One row per flight (``variant``, ``case``)."""
    from almpc.experiments.paper import _model, fly_with_control

    learner = cfg.options.get("learner") or cfg.learner or DEFAULT_LEARNER
    if learner == "sgd":
        raise ValueError("--learner: the epistemic experiment needs a learner with a posterior covariance "
                         "(e.g. rls), got 'sgd'")
    every = epistemic_cases(cfg, cfg.loops or 1)
    labels = [c[0] for c in every]
    if cases is not None and (not cases or any(c not in labels for c in cases)):
        raise ValueError(f"cases: expected names from {labels}, got {list(cases)}")
    chosen = [c for c in every if cases is None or c[0] in cases]
    variants = [v for v in EPISTEMIC_VARIANTS if cfg.controllers is None or v[1] in cfg.controllers]
    model = _model(cfg, True)
    rows = []
    for case, scenario, reference, duration, altitude in chosen:
        flight = dict(scenario=scenario, reference=reference, duration=duration, altitude=altitude)
        for label, name, options in variants:
            rows += fly_with_control(cfg, model, label, name, {"learner": learner, **options},
                                     CONTROL_OF.get(name), control_options={"learner": learner},
                                     log_subdir=f"epistemic/{case}/{label}", row_fields={"case": case},
                                     **flight)
    return rows


def epistemic_table(rows: list[dict]) -> str:
    """Aggregated rows as one line per case, one column per variant (position RMSE [m] mean ± std,
    change vs Static, crashes), then the win counts: each UA variant vs Static and vs its own
    constant-weight control, and epistemic vs aleatoric-only."""
    from almpc.experiments.paper import _beats, variant_table

    by_case, variants, lines = variant_table(rows, "case", "case")

    def wins(a: str, b: str, subset) -> str:
        pairs = [c for k, c in by_case.items() if k in subset and a in c and b in c]
        return f"{sum(_beats(c[a], c[b]) for c in pairs)}/{len(pairs)}"

    groups = {"test trajectories": set(TEST_TRAJECTORIES), "disturbances": {c[0] for c in DISTURBANCE_CASES}}
    lines += ["", "| variant | vs | " + " | ".join(groups) + " |", "|---|---|" + "---|" * len(groups)]
    for v in variants:
        if v == "static" or v.endswith("_fixed_weights"):
            continue
        others = ["static", v + "_fixed_weights"]
        if v.endswith("_epistemic"):
            others.append(v[: -len("_epistemic")])
        for o in others:
            if o in variants:
                lines.append(f"| {v} | {o} | " + " | ".join(wins(v, o, s) for s in groups.values()) + " |")
    return "\n".join(lines) + "\n\n(beats: fewer crashed seeds, or as many and a lower mean RMSE)\n"
