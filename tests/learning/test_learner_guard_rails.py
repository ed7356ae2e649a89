"""The online learners' guard rails: bad transitions skipped and counted, the last layer kept finite,
a diverging learner rolled back, and no change at all on clean data (the raw learner's arithmetic)."""

from __future__ import annotations

import numpy as np
import pytest

from almpc.learning.online import LEARNER_COUNTERS, GuardRails, KalmanLastLayer, RLSLastLayer, SGDLastLayer
from almpc.uncertainty.compiled import FastModelUT
from almpc.uncertainty.unscented import UnscentedTransform

from .test_online_learners import random_model, random_transition, shifted_truth

LEARNERS = ("sgd", "sgd_compiled", "rls", "kalman", "kalman_compiled")
DEFAULT_RAILS = GuardRails()


def make_learner(kind: str, model, guard=DEFAULT_RAILS, **kw):
    if kind == "rls":
        return RLSLastLayer(model, guard=guard, **kw)
    if kind.startswith("kalman"):
        fast = FastModelUT(model, UnscentedTransform())
        compiled = {"compiled": True, "forward": fast.features_and_step,
                    "output": fast.step_from_features} if kind == "kalman_compiled" else {}
        return KalmanLastLayer(model, noise_std=np.full(10, 2e-3), guard=guard, **compiled, **kw)
    if kind == "sgd":
        return SGDLastLayer(model, lr=kw.pop("lr", 5e-3), guard=guard, **kw)
    fast = FastModelUT(model, UnscentedTransform())
    return SGDLastLayer(model, lr=kw.pop("lr", 5e-3), guard=guard, compiled=True,
                        forward=fast.features_and_step, output=fast.step_from_features, **kw)


def clean_stream(seed: int, n: int, scale: float = 0.1):
    """``n`` transitions ``(x, u, x_next)`` of a model whose last layer is shifted (learnable)."""
    rng = np.random.default_rng(seed)
    model = random_model(rng)
    truth = shifted_truth(model, rng, scale=scale)
    stream = []
    for _ in range(n):
        x, u = random_transition(rng)
        stream.append((x, u, truth.step(x, u)))
    return model, stream


def nonzero(counters: dict) -> dict:
    """The guard rails' counts that are not 0 (``extrapolated_updates``, the Kalman filter's event
    count and not a guard rail's, left out)."""
    return {k: v for k, v in counters.items() if v and k != "extrapolated_updates"}


@pytest.mark.parametrize("kind", LEARNERS)
def test_clean_data_gives_the_raw_learners_layer_bit_for_bit(kind):
    model, stream = clean_stream(0, 120)
    raw, guarded = make_learner(kind, model, guard=None), make_learner(kind, model)
    for x, u, x_next in stream:
        e_raw = raw.observe(x, u, x_next)
        e_guarded = guarded.observe(x, u, x_next)
        assert e_guarded == pytest.approx(e_raw, rel=1e-12)
    for a, b in zip(raw.last_layer, guarded.last_layer, strict=True):
        np.testing.assert_array_equal(a, b)
    assert set(guarded.counters) == set(LEARNER_COUNTERS) and not nonzero(guarded.counters)
    # the filter's extrapolation count is its own, the same with or without guard rails
    assert guarded.counters["extrapolated_updates"] == raw.counters["extrapolated_updates"]


@pytest.mark.parametrize("kind", LEARNERS)
@pytest.mark.parametrize("defect", ["nan_velocity", "zero_quaternion"])
def test_a_bad_estimate_is_skipped_at_both_ends_and_counted(kind, defect):
    """The bad estimate ends one transition and starts the next: both skipped, the layer untouched."""
    model, stream = clean_stream(1, 30)
    learner, reference = make_learner(kind, model), make_learner(kind, model)
    for x, u, x_next in stream[:25]:
        learner.observe(x, u, x_next)
        reference.observe(x, u, x_next)
    x, u, x_next = stream[25]
    bad = x_next.copy()
    if defect == "nan_velocity":
        bad[3] = np.nan
    else:
        bad[6:10] = 0.0
    layer = learner.last_layer
    e1 = learner.observe(x, u, bad)
    e2 = learner.observe(bad, stream[26][1], stream[26][2])
    assert np.isnan(e1) and np.isnan(e2) and learner.last_prediction is None
    for a, b in zip(layer, learner.last_layer, strict=True):
        np.testing.assert_array_equal(a, b)
    key = "skipped_nonfinite" if defect == "nan_velocity" else "skipped_implausible"
    assert nonzero(learner.counters) == {key: 2}
    # learning goes on as if the two transitions never happened
    for x, u, x_next in stream[27:]:
        learner.observe(x, u, x_next)
        reference.observe(x, u, x_next)
    for a, b in zip(reference.last_layer, learner.last_layer, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=0)
        assert np.all(np.isfinite(a))
    learner.reset()
    assert learner.counters == dict.fromkeys(LEARNER_COUNTERS, 0)


@pytest.mark.parametrize("kind", LEARNERS)
def test_the_raw_learner_takes_the_nan_for_good(kind):
    """guard=None is the paper's learner: one NaN velocity makes the last layer NaN (today's behaviour)."""
    model, stream = clean_stream(2, 5)
    learner = make_learner(kind, model, guard=None)
    x, u, x_next = stream[0]
    bad = x_next.copy()
    bad[3] = np.nan
    learner.observe(x, u, bad)
    assert np.isnan(learner.last_layer[1]).any()
    assert set(learner.counters) == set(LEARNER_COUNTERS) and not nonzero(learner.counters)


@pytest.mark.parametrize("kind", LEARNERS)
def test_an_outlier_estimate_is_implausible_after_warm_up(kind):
    rails = GuardRails()
    model, stream = clean_stream(3, rails.warmup + 2)
    learner = make_learner(kind, model)
    for x, u, x_next in stream[:rails.warmup]:
        learner.observe(x, u, x_next)
    x, u, x_next = stream[rails.warmup]
    jump = x_next.copy()
    jump[3:6] += 3.0  # a 5.2 m/s velocity jump in one step: forward error ~27 >> 1e3 x the scale (~1e-3)
    layer = learner.last_layer
    assert learner.observe(x, u, jump) > 20.0
    np.testing.assert_array_equal(layer[1], learner.last_layer[1])
    assert nonzero(learner.counters) == {"skipped_implausible": 1}
    # the absolute bound holds from the first transition on
    fresh = make_learner(kind, model)
    far = x_next.copy()
    far[3:6] += 10.0  # forward error ~300 > max_forward_error = 100
    fresh.observe(x, u, far)
    assert nonzero(fresh.counters) == {"skipped_implausible": 1}


@pytest.mark.parametrize("kind", LEARNERS)
def test_untrusted_transitions_are_skipped_and_counted(kind):
    model, stream = clean_stream(4, 3)
    learner = make_learner(kind, model)
    x, u, x_next = stream[0]
    assert np.isnan(learner.observe(x, u, x_next, trusted=False))
    np.testing.assert_array_equal(learner.last_layer[1], model.last_layer[1])
    assert nonzero(learner.counters) == {"skipped_untrusted": 1}
    raw = make_learner(kind, model, guard=None)  # without guard rails `trusted` is ignored
    raw.observe(x, u, x_next, trusted=False)
    assert not np.array_equal(raw.last_layer[1], model.last_layer[1])


@pytest.mark.parametrize("kind", LEARNERS[:3])
def test_an_update_that_would_overflow_is_rejected(kind):
    model, stream = clean_stream(5, 4, scale=0.5)
    # finite settings whose every update overflows to inf/NaN
    kw = {"prior_variance": 1.5e308} if kind == "rls" else {"lr": 1.7e308}
    with np.errstate(over="ignore", invalid="ignore"):
        learner = make_learner(kind, model, guard=GuardRails(stable_step=None), **kw)  # (no cap)
        for x, u, x_next in stream:
            learner.observe(x, u, x_next)
            for a in learner.last_layer:
                assert np.all(np.isfinite(a))
    assert nonzero(learner.counters) == {"rejected_update": len(stream)}
    for a, b in zip(learner.last_layer, model.last_layer, strict=True):  # every step undone
        np.testing.assert_array_equal(a, b)
    if kind != "rls":
        assert learner.num_buffered == 0


@pytest.mark.parametrize("kind", ["sgd", "sgd_compiled"])
def test_a_diverging_learner_rolls_back_to_the_offline_layer(kind):
    """lr far beyond SGD's stability limit: the forward error grows geometrically; after
    ``divergence_steps`` steps above ``divergence_factor`` times the reference layer's, the layer
    is the offline one again (no snapshot was good), the buffer empty; every layer stays finite."""
    rails = GuardRails(divergence_steps=10, stable_step=None)  # (the stability cap off)
    model, stream = clean_stream(6, 200, scale=0.05)
    learner = make_learner(kind, model, guard=rails, lr=0.6, batch_size=4)
    W0, b0 = model.last_layer
    errors, rolled_at = [], None
    for k, (x, u, x_next) in enumerate(stream):
        errors.append(learner.observe(x, u, x_next))
        assert all(np.all(np.isfinite(a)) for a in learner.last_layer)
        if learner.counters["rolled_back"] and rolled_at is None:
            rolled_at = k
            np.testing.assert_array_equal(learner.last_layer[0], W0)
            np.testing.assert_array_equal(learner.last_layer[1], b0)
            assert learner.num_buffered == 0
    assert rolled_at is not None and rolled_at < 80
    assert max(errors[:rolled_at + 1]) > 10 * rails.divergence_factor * np.median(errors[:5])
    assert learner.counters["rolled_back"] >= 1 and learner.counters["rejected_update"] == 0


def test_a_learner_that_converges_is_never_rolled_back_and_snapshots_its_layer():
    """The reference layer follows a learner that does better (snapshots), so a later rollback
    would return to the learned layer, not the offline one."""
    model, stream = clean_stream(7, 400, scale=0.1)
    learner = make_learner("sgd_compiled", model, lr=2e-2)
    for x, u, x_next in stream:
        learner.observe(x, u, x_next)
    assert learner.counters == dict.fromkeys(LEARNER_COUNTERS, 0)
    good_W = learner._guard.good[0]
    assert not np.array_equal(good_W, model.last_layer[0])


def test_a_broken_backbone_is_skipped_as_non_finite():
    rng = np.random.default_rng(8)
    model = random_model(rng)
    model.weights[0][0, 0] = np.nan  # (this test's own model)
    x, u = random_transition(rng)
    for kind in LEARNERS:
        learner = make_learner(kind, model)
        learner.observe(x, u, x)
        assert nonzero(learner.counters) == {"skipped_nonfinite": 1}
        assert all(np.all(np.isfinite(a)) for a in learner.last_layer)


@pytest.mark.parametrize("field, value", [("outlier_factor", 0.0), ("max_forward_error", float("nan")),
                                          ("warmup", 0), ("divergence_steps", 2.5)])
def test_guard_rails_are_validated(field, value):
    with pytest.raises(ValueError, match=field):
        GuardRails(**{field: value})
    with pytest.raises(ValueError, match="guard"):
        SGDLastLayer(random_model(np.random.default_rng(0)), guard=True)


@pytest.mark.parametrize("kind", ["sgd", "sgd_compiled"])
def test_each_rollback_lowers_the_rate_until_the_learner_stops_diverging(kind):
    """The same diverging lr 0.6: every rollback halves the rate it steps at (counted), down to the
    floor; once the rate is stable the rollbacks stop and the last layer converges (its forward
    error at the end is below the offline layer's). Without guard rails the rate stays and the
    layer blows up (beyond 1e10 x its offline size, or non-finite); reset restores the rate."""
    rails = GuardRails(divergence_steps=10, stable_step=None)  # (the stability cap off)
    model, stream = clean_stream(6, 600, scale=0.05)
    learner = make_learner(kind, model, guard=rails, lr=0.6, batch_size=4)
    scales, errors = [], []
    for x, u, x_next in stream:
        errors.append(learner.observe(x, u, x_next))
        scales.append(learner.rate_scale)
    c = learner.counters
    assert c["lr_lowered"] == c["rolled_back"] >= 1 and learner.lr == 0.6  # the configured rate is kept
    assert learner.rate_scale == pytest.approx(0.5 ** c["lr_lowered"]) and learner.rate_scale >= 0.01
    assert np.all(np.diff(scales) <= 0)  # never raised in the flight
    last_rollback = int(np.flatnonzero(np.diff(scales))[-1]) + 1
    assert last_rollback < 300  # the rollbacks stop ...
    offline = SGDLastLayer(model, lr=1e-300, guard=None)  # (a learner that does not move)
    tail = [offline.observe(x, u, x_next) for x, u, x_next in stream[-100:]]
    assert np.mean(errors[-100:]) < np.mean(tail)  # ... and the layer learns
    learner.reset()
    assert learner.rate_scale == 1.0 and learner.counters["lr_lowered"] == 0
    raw = make_learner(kind, model, guard=None, lr=0.6, batch_size=4)
    with np.errstate(over="ignore", invalid="ignore"):
        for x, u, x_next in stream[:200]:
            raw.observe(x, u, x_next)
    blown = np.max(np.abs(raw.last_layer[0])) > 1e10 * np.max(np.abs(model.last_layer[0]))
    assert raw.rate_scale == 1.0 and (blown or not np.all(np.isfinite(raw.last_layer[0])))


@pytest.mark.parametrize("kind", ["sgd", "sgd_compiled"])
def test_the_stability_cap_keeps_a_rate_beyond_the_limit_from_diverging(kind):
    """lr 0.6 with the default rails: every step is capped at 0.1 / max ||[phi, 1]||^2 (counted), the
    layer never diverges (no rollback) and it learns: the last forward errors are below the offline
    layer's. The paper's rate on the same data is never capped (bit for bit the raw learner's)."""
    model, stream = clean_stream(6, 300, scale=0.05)
    learner = make_learner(kind, model, lr=0.6, batch_size=4)
    errors = [learner.observe(x, u, x_next) for x, u, x_next in stream]
    c = learner.counters
    assert c["rolled_back"] == 0 and c["lr_capped"] == len(stream) and c["rejected_update"] == 0
    offline = SGDLastLayer(model, lr=1e-300, guard=None)
    tail = [offline.observe(x, u, x_next) for x, u, x_next in stream[-100:]]
    assert np.mean(errors[-100:]) < 0.5 * np.mean(tail)
    slow, raw = make_learner(kind, model, lr=2e-4), make_learner(kind, model, lr=2e-4, guard=None)
    for x, u, x_next in stream:
        slow.observe(x, u, x_next)
        raw.observe(x, u, x_next)
    assert slow.counters["lr_capped"] == 0
    np.testing.assert_array_equal(slow.last_layer[0], raw.last_layer[0])


def test_the_rate_floor_and_its_arguments():
    rails = GuardRails(rollback_lr_factor=0.1, min_lr_fraction=0.05)
    from almpc.learning.online import _Guard

    g = _Guard(rails)
    g.reset((np.zeros(2),))
    for expected in (0.1, 0.05, 0.05):
        g.lower_rate()
        assert g.rate_scale == pytest.approx(expected)
    assert g.counters["lr_lowered"] == 2  # the third lowering changed nothing: not counted
    for kw in ({"rollback_lr_factor": 0.0}, {"min_lr_fraction": 1.5}, {"rollback_lr_factor": float("nan")},
               {"stable_step": 0.0}, {"stable_step": float("inf")}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            GuardRails(**kw)


SHOCKABLE = ("sgd", "sgd_compiled", "kalman", "kalman_compiled")  # (the learners with set_last_layer)


def noisy_stream(seed: int, n: int, noise: float = 1e-3, change_at: int | None = None):
    """``n`` transitions of a shifted (learnable) truth with Gaussian noise of std ``noise`` on the
    measured position, velocity and body rate; from ``change_at`` on the truth is shifted once more
    (the world changed, as with a payload)."""
    rng = np.random.default_rng(seed)
    model = random_model(rng)
    truth = shifted_truth(model, rng, scale=0.05)
    later = shifted_truth(truth, rng, scale=0.1)
    stream = []
    for k in range(n):
        x, u = random_transition(rng)
        x_next = (later if change_at is not None and k >= change_at else truth).step(x, u)
        x_next[:6] += noise * rng.standard_normal(6)
        x_next[10:] += noise * rng.standard_normal(3)
        stream.append((x, u, x_next))
    return model, stream


def shock(learner, rng, scale: float = 0.5) -> None:
    """The fault ``learner_shock``: relative Gaussian noise of std ``scale`` on the current layer."""
    W, b = learner.last_layer
    learner.set_last_layer(W * (1 + scale * rng.standard_normal(W.shape)),
                           b * (1 + scale * rng.standard_normal(b.shape)))


def test_the_paired_evidence_rolls_back_when_the_closed_form_says():
    """A current layer ``r`` times worse than the reference on every transition (constant errors):
    ``z = r - 1`` clipped at ``cusum_clip``, ``S_n = n (z - drift)``, rolled back at the first ``n``
    with ``S_n >= threshold``: ratio 2 -> 40, 3.5 -> 10, 100 -> 4 (clipped at 6), 1.4 (below 1 + drift)
    never; the mean-ratio rule (factor 4) never fires below ratio 4. The offline layer's CUSUM fires
    at the same count when the reference is as bad as the current layer and rolls back to the
    offline layer. No snapshot while ``S > 0`` or ``S_off > 0``."""
    from almpc.learning.online import _Guard

    rails = GuardRails()
    for ratio, expected in ((2.0, 40), (100.0, 4), (1.4, None), (3.5, 10)):
        g = _Guard(rails)
        g.reset((np.zeros(2),))
        fired = next((n for n in range(1, 1001) if g.record(ratio * 1e-3, 1e-3, ratio * 1e-3)), None)
        assert fired == expected, ratio
        if expected is None:
            assert g.evidence == 0.0 and g.streak == 0
        # the same excess over the offline layer while the reference is as bad (a shocked snapshot)
        g = _Guard(GuardRails(cusum_offline=True))
        g.reset((np.zeros(2),))
        targets = [g.record(ratio * 1e-3, ratio * 1e-3, 1e-3) for _ in range(expected or 1000)]
        assert targets[-1] == ("offline" if expected else "") and not any(targets[:-1]), ratio
    g = _Guard(rails)
    g.reset((np.zeros(2),))
    for _ in range(rails.snapshot_every):  # better than the reference on every transition
        g.record(0.5e-3, 1e-3, 1e-3)
    assert g.evidence == g.evidence_off == 0.0 and g.snapshot_due()
    for name in ("evidence", "evidence_off"):  # pending evidence: mean(e) <= mean(e_ref) is not enough
        setattr(g, name, 1.0)
        assert not g.snapshot_due()
        setattr(g, name, 0.0)


@pytest.mark.parametrize("kind", SHOCKABLE)
def test_a_shocked_layer_is_rolled_back_within_a_few_transitions(kind):
    """300 noisy transitions (no rollback), then the layer gets the fault's relative noise 0.5: the
    paired evidence rolls it back to the last good layer within 8 transitions (the mean-ratio rule
    alone needs its 50); the layer after it is the reference layer, finite, and the learner goes on
    learning without a second rollback."""
    model, stream = noisy_stream(10, 450)
    rng = np.random.default_rng(11)
    learner = make_learner(kind, model)
    old_rule = make_learner(kind, model, guard=GuardRails(cusum_threshold=1e300))
    for x, u, x_next in stream[:300]:
        learner.observe(x, u, x_next)
        old_rule.observe(x, u, x_next)
    assert nonzero(learner.counters) == {}
    good = [a.copy() for a in learner._guard.good]
    shock(learner, rng)
    shock(old_rule, np.random.default_rng(11))
    rolled_at = old_rolled_at = None
    for k, (x, u, x_next) in enumerate(stream[300:]):
        learner.observe(x, u, x_next)
        old_rule.observe(x, u, x_next)
        if rolled_at is None and learner.counters["rolled_back"]:
            rolled_at = k
            W, b = learner.last_layer
            ref_W, ref_b = (good[0], good[1]) if kind.startswith("sgd") else (good[0][:, :-1], good[0][:, -1])
            np.testing.assert_array_equal(W, ref_W)
            np.testing.assert_array_equal(b, ref_b)
        if old_rolled_at is None and old_rule.counters["rolled_back"]:
            old_rolled_at = k
    assert rolled_at is not None and rolled_at < 8
    assert old_rolled_at is None or old_rolled_at >= GuardRails().divergence_steps - 1
    assert learner.counters["rolled_back"] == 1 and all(np.all(np.isfinite(a)) for a in learner.last_layer)


@pytest.mark.parametrize("kind", LEARNERS)
def test_no_rollback_on_a_noisy_stream_whose_world_changes(kind):
    """Noisy transitions whose truth shifts at k = 200 (a payload): the current layer adapts, the
    reference does not, so ``e - e_ref`` is negative or small: no guard fires in 500 transitions."""
    model, stream = noisy_stream(12, 500, change_at=200)
    learner = make_learner(kind, model)
    for x, u, x_next in stream:
        learner.observe(x, u, x_next)
    assert nonzero(learner.counters) == {}
    assert learner._guard.evidence < GuardRails().cusum_threshold / 4


@pytest.mark.parametrize("kind", SHOCKABLE)
def test_a_shocked_layer_that_became_the_reference_is_rolled_back_to_the_offline_one(kind):
    """With ``cusum_offline``: the shocked layer is made the reference (as a snapshot right after the
    shock can): the paired
    evidence against the reference sees nothing, the one against the offline layer rolls the layer
    back to the offline layer within 40 transitions (measured: SGD 27, Kalman 12; this shock is
    2-4 times the offline layer's error, the learned layer it replaced was better than that); the offline
    layer is then the reference."""
    model, stream = noisy_stream(13, 340)
    learner = make_learner(kind, model, guard=GuardRails(cusum_offline=True))
    default = make_learner(kind, model)  # (cusum_offline off by default: no roll-back here)
    for x, u, x_next in stream[:300]:
        learner.observe(x, u, x_next)
    for x, u, x_next in stream[:300]:
        default.observe(x, u, x_next)
    for lrn in (learner, default):
        shock(lrn, np.random.default_rng(14))
        lrn._guard.take_snapshot((lrn._W, lrn._b) if kind.startswith("sgd") else (lrn._theta, lrn._P))
    for x, u, x_next in stream[300:]:
        default.observe(x, u, x_next)
    assert default.counters["rolled_back"] == 0
    g = learner._guard
    rolled_at = next(k for k, (x, u, x_next) in enumerate(stream[300:])
                     if learner.observe(x, u, x_next) is not None and learner.counters["rolled_back"])
    assert rolled_at < 40 and learner.counters["rolled_back"] == 1 and g.good_is_offline
    for a, b in zip(learner.last_layer, model.last_layer, strict=True):
        np.testing.assert_array_equal(a, b)
