"""Fig. 8's experiment: the three variants, the gain lock reaching the learner, per-window columns."""

from __future__ import annotations

from almpc.experiments import paper


def test_mass_growth_flies_static_adaptive_and_adaptive_with_the_gain_lock(tmp_path, monkeypatch):
    seen = []
    real_fly = paper.fly

    def spy(setup, **kw):
        seen.append((setup.controller, setup.scenario, setup.options.get("gain_lock", "none")))
        return real_fly(setup, **kw)

    monkeypatch.setattr(paper, "fly", spy)
    cfg = paper.ExperimentConfig(out=str(tmp_path), duration=0.3, seeds=1, save_logs=True)
    rows, md = paper.run_experiment("mass_growth", cfg)
    for label in ("static", "adaptive", "adaptive_gain_lock"):  # one log per variant, none overwritten
        controller = "static" if label == "static" else "adaptive"
        assert (tmp_path / "logs" / label / f"{controller}_mass_growth_circle_s0.npz").is_file()
    assert [r["variant"] for r in rows] == ["static", "adaptive", "adaptive_gain_lock"]
    assert seen == [("static", "mass_growth", "none"), ("adaptive", "mass_growth", "none"),
                    ("adaptive", "mass_growth", "collective")]
    for r in rows:
        assert r["crashed"] == 0
        assert len(r["rmse_per_10s_m"]) == len(r["forward_error_per_10s"]) == 1
        assert len(r["last_layer_change_per_10s"]) == 1
    static, adaptive, locked = rows
    assert static["last_layer_change_per_10s"] == [0.0]  # no online learning
    assert adaptive["last_layer_change_per_10s"][0] > 0 and locked["last_layer_change_per_10s"][0] > 0
    assert "adaptive_gain_lock" in md.read_text()


def test_mass_growth_controller_subset_keeps_both_adaptive_variants(tmp_path):
    cfg = paper.ExperimentConfig(out=str(tmp_path), duration=0.1, seeds=1, controllers=("adaptive",))
    rows = paper.run_mass_growth(cfg)
    assert [r["variant"] for r in rows] == ["adaptive", "adaptive_gain_lock"]
