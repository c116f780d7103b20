"""Every committed table under docs/results reads as a table (a CSV with a header, plain or gzipped)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
TABLES = sorted(p for p in RESULTS.rglob("*") if p.name.endswith((".csv", ".csv.gz")))


def test_there_are_committed_tables():
    assert len(TABLES) > 50


@pytest.mark.parametrize("path", TABLES, ids=[str(p.relative_to(RESULTS)) for p in TABLES])
def test_every_committed_table_reads_as_a_table(path):
    df = pd.read_csv(path)
    assert len(df.columns) > 0 and not any(str(c).startswith("Unnamed") for c in df.columns)
