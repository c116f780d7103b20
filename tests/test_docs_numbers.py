"""The headline numbers of the documents, recomputed from their committed records, so they cannot drift.

A table marked `<!-- numbers: table -->` (README.md's results table) has one agent per row, named by its `record`
cell (a results directory); its `success` ("mean +- half", 95% t-interval over seeds of the final test phase),
`per mode` and `matched accuracy` cells are compared with `results.summarize_frames` of that record at the printed
precision. A table marked `<!-- numbers: claims root=DIR -->` (docs/RESULTS.md's claims table) names records inline,
relative to DIR: `` `fig5_3/cohac` 0.92 ± 0.14 ``, `` `fig5_9/cohac` per mode 0.40 / 0.94 / 0.00 ``,
`` `fig5_12/cohac_mlp` accuracy 0.896 ``, `` `fig5_11/cohac_5modules` modules [2, 4, 2, 3, 3] ``; each is checked.
"""

from __future__ import annotations

import functools
import os
import re

import pytest

from cohac_jax import results as R

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MARK = re.compile(r"<!--\s*numbers:\s*(\w+)\s*(.*?)\s*-->")
NUM = r"(\d+\.\d+)"


def marked_tables(path: str) -> list[tuple[str, dict[str, str], list[dict[str, str]]]]:
    """Every marked table of a markdown file: (kind, marker options, rows as {header: cell})."""
    lines = open(os.path.join(ROOT, path), encoding="utf-8").read().splitlines()
    out = []
    for i, line in enumerate(lines):
        m = MARK.search(line)
        if not m:
            continue
        opts = dict(kv.split("=", 1) for kv in m.group(2).split())
        j = i + 1
        while j < len(lines) and not lines[j].startswith("|"):
            j += 1
        table = []
        while j < len(lines) and lines[j].startswith("|"):
            table.append([c.strip() for c in lines[j].strip().strip("|").split("|")])
            j += 1
        header, rows = table[0], table[2:]
        out.append((m.group(1), opts, [dict(zip(header, r, strict=False)) for r in rows]))
    return out


@functools.cache
def summary_of(record: str) -> dict:
    """`summarize_frames` of a record; the detector's accuracy from its summary.json where it keeps no train.csv."""
    from cohac_jax.envs.mode_table import n_modes_of

    d = R.load(os.path.join(ROOT, record))
    s = R.summarize_frames(d["tests"], d["train"], d["windows"], n_modes=n_modes_of(d["config"]["env"]))
    if "detector_matched_accuracy" not in s and "detector_matched_accuracy" in d["summary"]:
        s["detector_matched_accuracy"] = d["summary"]["detector_matched_accuracy"]
        s["modules_used"] = d["summary"].get("modules_used")
    return s


def decimals(text: str) -> int:
    return len(text.split(".")[1])


def check_success(s: dict, mean: str, half: str, where: str) -> None:
    fs = s["final_success"]
    assert f"{fs['mean']:.{decimals(mean)}f}" == mean, f"{where}: success mean {fs['mean']:.4f}, printed {mean}"
    assert f"{fs['ci95']:.{decimals(half)}f}" == half, f"{where}: interval {fs['ci95']:.4f}, printed {half}"


def check_per_mode(s: dict, printed: str, where: str) -> None:
    cells = [c.strip() for c in printed.split("/")]
    per_mode = [v["mean"] for _, v in sorted(s["final_success_per_mode"].items(), key=lambda kv: int(kv[0]))]
    got = [f"{v:.{decimals(c)}f}" for v, c in zip(per_mode, cells, strict=False)]
    assert len(cells) == len(per_mode) and got == cells, f"{where}: per mode {got}, printed {cells}"


def check_accuracy(s: dict, printed: str, where: str) -> None:
    acc = s["detector_matched_accuracy"]["mean"]
    assert f"{acc:.{decimals(printed)}f}" == printed, f"{where}: matched accuracy {acc:.4f}, printed {printed}"


def _cases(kind: str) -> list:
    out = []
    for path in ("README.md", "docs/RESULTS.md"):
        for k, opts, rows in marked_tables(path):
            if k == kind:
                out += [
                    pytest.param(path, opts, row, id=f"{path}:{row.get('record') or row[next(iter(row))][:40]}")
                    for row in rows
                ]
    return out


@pytest.mark.parametrize("path,opts,row", _cases("table"))
def test_results_table_row_matches_its_record(path, opts, row):
    record = row["record"].strip("`")
    s = summary_of(record)
    mean, half = re.fullmatch(NUM + r" \+- " + NUM, row["success"]).groups()
    check_success(s, mean, half, record)
    check_per_mode(s, row["per mode"], record)
    if row.get("matched accuracy"):
        check_accuracy(s, row["matched accuracy"], record)
    else:
        assert "detector_matched_accuracy" not in s or not row.get("matched accuracy")


@pytest.mark.parametrize("path,opts,row", _cases("claims"))
def test_claims_table_numbers_match_their_records(path, opts, row):
    root = opts["root"]
    text = " ".join(row.values())
    checked = 0
    for label, mean, half in re.findall(r"`([\w/-]+)` " + NUM + r" ± " + NUM, text):
        check_success(summary_of(os.path.join(root, label)), mean, half, label)
        checked += 1
    for label, modes in re.findall(r"`([\w/-]+)` per mode ([\d. /]+\d)", text):
        check_per_mode(summary_of(os.path.join(root, label)), modes, label)
        checked += 1
    for label, acc in re.findall(r"`([\w/-]+)` accuracy " + NUM, text):
        check_accuracy(summary_of(os.path.join(root, label)), acc, label)
        checked += 1
    for label, mods in re.findall(r"`([\w/-]+)` modules \[([\d, ]+)\]", text):
        used = summary_of(os.path.join(root, label))["modules_used"]
        assert [int(x) for x in mods.split(",")] == list(used), f"{label}: modules {used}, printed [{mods}]"
        checked += 1
    assert checked, f"no number found in the claims row {text[:80]!r}"


def test_both_documents_have_their_marked_tables():
    assert _cases("table"), "README.md lost its <!-- numbers: table --> marker"
    assert _cases("claims"), "docs/RESULTS.md lost its <!-- numbers: claims --> marker"
