"""The programmatic API: import cohac_jax, train in-process, evaluate, load from disk."""

import pytest

import cohac_jax


def test_train_evaluate_load(tmp_path):
    assert "quick" in cohac_jax.presets.names()
    cfg = cohac_jax.presets.get("quick-smoke").runs[1][1]  # hac
    assert isinstance(cfg, cohac_jax.Config) and cfg.agent == "hac"
    res = cohac_jax.train(cfg.replace(hac=cfg.hac.replace(gamma=0.95)), seeds=[3, 4], out=str(tmp_path))
    assert res.tests["seed"].unique().tolist() == [3, 4] and len(res.train) == 6 * 2
    ev = cohac_jax.evaluate(res, episodes_per_mode=2)
    assert sorted(ev["mode"].unique()) == [0, 1] and ev["success"].between(0, 1).all()
    back = cohac_jax.load(str(tmp_path))
    assert back.config["hac"]["gamma"] == 0.95 and back.state is None
    assert back.tests.drop(columns="chunk").equals(res.tests.drop(columns="chunk").reset_index(drop=True))


def test_population_equals_each_setting_alone():
    """2 settings of traced hyper-parameters (twelve fields between them) as one program give each setting's
    metrics run alone. 2 settings x 2 seeds: the shapes of the searches' populations (test_search), so the suite
    compiles this program once."""
    import numpy as np

    cfg = cohac_jax.presets.get("quick-smoke").runs[0][1].replace(seeds=(0, 1))  # cohac
    population = [
        {"detector.phi": 0.05, "hac.noise": 0.3, "detector.sigma": 0.2, "detector.alpha": 0.1, "hac.actor_lr": 3e-3}
        | {"hac.subgoal_test_prob": 0.9},
        {"detector.lr": 1e-2, "detector.delta": 0.1, "hac.critic_lr": 1e-4, "hac.gamma": 0.9}
        | {"hac.random_action_prob": 0.6, "detector.window_alpha": 0.5},
    ]
    pop = cohac_jax.train(cfg, population=population)
    # another population of the same shapes reuses the compiled programs
    from cohac_jax.experiment import programs as protocol

    programs = (protocol.train_chunk, protocol.test_phase, protocol._init_runs)
    compiled = [f._cache_size() for f in programs]
    other = [{"detector.phi": 0.3 + 0.1 * k, "hac.tau": 0.01} for k in range(2)]
    cohac_jax.train(cfg, population=other)
    assert [f._cache_size() for f in programs] == compiled
    assert pop.train["setting"].nunique() == 2 and pop.train["run"].nunique() == 4
    parts = pop.settings()
    cols = ["episode", "seed", "length", "success", "critic_loss_0", "steps_module_0", "steps_module_1"]
    for k, setting in enumerate(population):
        for name, v in setting.items():  # the split config carries the setting's values
            section, field = name.split(".")
            assert getattr(getattr(parts[k].config, section), field) == v
        alone = cohac_jax.train(parts[k].config)
        assert parts[k].config.population == () and alone.config == parts[k].config
        a, p = alone.train[cols].reset_index(drop=True), parts[k].train[cols].reset_index(drop=True)
        np.testing.assert_allclose(p.to_numpy(float), a.to_numpy(float), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(parts[k].tests["success"], alone.tests["success"].to_numpy(), atol=1e-6)
        if len(alone.windows):
            assert (parts[k].windows["active"].to_numpy() == alone.windows["active"].to_numpy()).all()
    # the settings really differ: not every setting gives the same training
    losses = [p.train["critic_loss_0"].to_numpy() for p in parts]
    assert any(not np.allclose(losses[0], x) for x in losses[1:])


def test_population_rejects_bad_settings():
    import pytest

    cfg = cohac_jax.presets.get("quick-smoke").runs[0][1]
    with pytest.raises(cohac_jax.ConfigError, match="shape-changing"):
        cfg.replace(population=({"detector.window": 10},))
    with pytest.raises(cohac_jax.ConfigError, match="phi"):
        cfg.replace(population=({"detector.phi": 2.0},))
    with pytest.raises(cohac_jax.ConfigError, match="population"):
        cfg.replace(population=(0.3,))
    # the window test as per-run data exists for the softmax detector without the persistent buffer only
    hac = cohac_jax.presets.get("quick-smoke").runs[1][1]
    with pytest.raises(cohac_jax.ConfigError, match=r"population\[0\].*spawn_test.*softmax"):
        hac.replace(population=({"detector.spawn_test": "thesis"},))
    with pytest.raises(cohac_jax.ConfigError, match=r"population\[1\].*persistent_buffer"):
        buffered = cfg.replace(agent="cohac_buffer", detector=cfg.detector.replace(persistent_buffer=True))
        buffered.replace(population=({}, {"detector.close_at_episode_end": True}))
    with pytest.raises(cohac_jax.ConfigError, match="action_rows"):
        cfg.replace(population=({"detector.action_rows": [-1]},))


def test_population_with_shape_changing_fields_runs_one_program_per_group():
    """Settings that change shapes (here the detector window) are grouped, one compiled program per group, and
    each setting still gives what it gives alone; the result keeps the population's order. Window 20 is the
    preset's own: that group and setting 2 alone reuse the programs of the test above."""
    import numpy as np

    from cohac_jax.experiment import programs as protocol

    cfg = cohac_jax.presets.get("quick-smoke").runs[0][1].replace(seeds=(0, 1))
    population = [
        {"detector.window": 20, "detector.phi": 0.1},
        {"detector.window": 30},
        {"detector.window": 20, "detector.phi": 0.3, "hac.noise": 0.2},
    ]
    groups = cohac_jax.api.population_groups(cfg, population)
    assert [idx for _, idx in groups] == [[0, 2], [1]]
    before = protocol.train_chunk._cache_size()
    pop = cohac_jax.train(cfg, population=population)
    assert protocol.train_chunk._cache_size() - before <= 2 and pop.summary["groups"] == 2
    assert sorted(pop.train["setting"].unique()) == [0, 1, 2] and pop.train["run"].nunique() == 6
    parts = pop.settings()
    for k, part in enumerate(parts):
        assert part.config.detector.window == population[k]["detector.window"]
    for k in (1, 2):  # one setting of each group trained alone
        part = parts[k]
        alone = cohac_jax.train(part.config)
        np.testing.assert_allclose(part.tests["success"], alone.tests["success"].to_numpy(), atol=1e-6)
        np.testing.assert_array_equal(part.train["length"].to_numpy(), alone.train["length"].to_numpy())
        assert part.summary["values"] == population[k]
    with pytest.raises(cohac_jax.ConfigError, match="unknown field"):
        cohac_jax.train(cfg, population=[{"detector.windw": 3}])
