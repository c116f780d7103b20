"""A results directory whose large tables are stored gzipped (`<table>.csv.gz`, as the committed records under
docs/results keep them) loads like the plain one."""

import gzip
import json
import os
import shutil

import numpy as np
import pandas as pd

from cohac_jax import results as R


def _write_dir(path: str) -> None:
    store = R.ResultsStore(path)
    rng = np.random.default_rng(0)
    store.add(
        "tests",
        pd.DataFrame(
            {
                "chunk": 0,
                "seed": [0, 1],
                "run": [0, 1],
                "phase": 0,
                "after_episodes": 10,
                "mode": 0,
                "success": [0.25, 0.5],
                "mean_length": [100.0, 90.0],
            }
        ),
    )
    store.add(
        "train",
        pd.DataFrame(
            {
                "chunk": 0,
                "seed": np.repeat([0, 1], 5),
                "run": np.repeat([0, 1], 5),
                "episode": np.tile(np.arange(5), 2),
                "length": rng.integers(1, 200, 10),
                "success": rng.random(10),
            }
        ),
    )
    store.add(
        "windows",
        pd.DataFrame(
            {"chunk": 0, "seed": [0, 0], "run": [0, 0], "episode": [0, 1], "true_mode": [0, 1], "active": [0, 1]}
        ),
    )
    store.flush()
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump({"agent": "cohac"}, f)


def _gzip(path: str) -> None:
    with open(path, "rb") as src, gzip.GzipFile(path + ".gz", "wb", mtime=0) as dst:
        shutil.copyfileobj(src, dst)
    os.remove(path)


def test_gzipped_table_loads_like_plain(tmp_path):
    plain, packed = str(tmp_path / "plain"), str(tmp_path / "packed")
    os.makedirs(plain)
    _write_dir(plain)
    shutil.copytree(plain, packed)
    _gzip(os.path.join(packed, "train.csv"))
    _gzip(os.path.join(packed, "windows.csv"))
    a, b = R.load(plain), R.load(packed)
    assert len(b["train"]) == 10
    for t in R.TABLES:
        pd.testing.assert_frame_equal(a[t], b[t])


def test_plain_table_wins_over_gzipped(tmp_path):
    """Where both exist (a run written after the record was packed), the plain table is the one read."""
    d = str(tmp_path / "both")
    os.makedirs(d)
    _write_dir(d)
    stale = pd.DataFrame({"chunk": [0], "seed": [9], "run": [9], "episode": [0]})
    stale.to_csv(os.path.join(d, "train.csv.gz"), index=False)  # pandas infers gzip from the name
    assert R.load(d)["train"]["seed"].tolist() == [0] * 5 + [1] * 5
