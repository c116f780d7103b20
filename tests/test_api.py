"""The programmatic API: import cohac_jax, train in-process, evaluate, load from disk."""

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
