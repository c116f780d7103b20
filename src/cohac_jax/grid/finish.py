"""The end of a grid job (`cohac_jax.grid`): each member's summary, the figures, the claim table, the archive."""

from __future__ import annotations

import json
import os
import tarfile
from typing import Any

from cohac_jax.grid.status import link_file


def finish_members(states: list, out: str) -> None:
    """Each member's summary.json: the job's own when it finished, else one computed from the prefix."""
    from cohac_jax import results as R

    for s in states:
        own = os.path.join(s.dir, "summary.json")
        for m in s.job.members:
            dst = os.path.join(out, m.preset, m.label)
            if s.status == "done" and os.path.exists(own):
                if m.setting is None:
                    link_file(own, os.path.join(dst, "summary.json"))
                else:  # a packed job: its member's setting
                    with open(own) as f:
                        summary = R.setting_summary(json.load(f), m.setting)
                    R.atomic_write_json(os.path.join(dst, "summary.json"), summary)
                continue
            d = R.load(dst)
            summary = R.summarize_frames(d["tests"], d["train"], d["windows"], n_modes=m.config.env.n_modes)
            summary.update(agent=m.config.agent, finished=False, episodes_done=s.episodes_done, device=s.device)
            R.atomic_write_json(os.path.join(dst, "summary.json"), summary)


def figures(out: str, preset_names: list[str], echo: Any) -> None:
    from cohac_jax import plots

    for name in preset_names:
        try:
            for path in plots.draw_all(os.path.join(out, name), os.path.join(out, "figures", name)):
                echo(f"wrote {path}")
        except Exception as e:  # a figure's failure must not cost the tables or the claim table
            echo(f"figures of {name} FAILED: {type(e).__name__}: {e}")


def claims(out: str, states: list, echo: Any) -> None:
    """`grid.report`'s table of every preset agent: claims.md and claims.json."""
    from cohac_jax import results as R
    from cohac_jax.grid import report

    rows = []
    for s in states:
        for m in s.job.members:
            rows += report.rows_of(R.load(os.path.join(out, m.preset, m.label)), f"{m.preset}/{m.label}")
    rows.sort(key=lambda r: r["dir"])
    text = report.table(rows)
    R.atomic_write_text(os.path.join(out, "claims.md"), text + "\n")
    R.atomic_write_json(os.path.join(out, "claims.json"), rows)
    echo(text)


def write_archive(out: str, path: str, part_bytes: int = 15 * 2**20) -> list[str]:
    """A gzipped tar of `out` without checkpoints, locks or temporary files; returns the files written.
    A preset's tables are hard links to its job's, so each table is stored once. Over `part_bytes` (the
    device returns files of at most 16 MiB) it is split into `path.part00`, `path.part01`, ... (rejoin with
    `cat path.part* > path`); stale parts or a stale whole file of an earlier write are removed."""
    import glob

    real = os.path.realpath(path)

    def keep(info: tarfile.TarInfo) -> tarfile.TarInfo | None:
        base = os.path.basename(info.name)
        if base in ("checkpoints", ".lock") or base.startswith(".tmp") or ".tmp-link" in base:
            return None
        return info

    tmp = path + ".tmp"
    with tarfile.open(tmp, "w:gz") as tar:
        for name in sorted(os.listdir(out)):
            full = os.path.join(out, name)
            if os.path.realpath(full).startswith(real):
                continue
            tar.add(full, arcname=os.path.join(os.path.basename(os.path.normpath(out)), name), filter=keep)
    stale = set(glob.glob(glob.escape(path) + ".part[0-9][0-9]"))
    if os.path.getsize(tmp) <= part_bytes:
        os.replace(tmp, path)
        written = [path]
    else:
        written = []
        with open(tmp, "rb") as f:
            for k, block in enumerate(iter(lambda: f.read(part_bytes), b"")):
                part = f"{path}.part{k:02d}"
                with open(part + ".tmp", "wb") as g:
                    g.write(block)
                os.replace(part + ".tmp", part)
                written.append(part)
        os.unlink(tmp)
        stale.add(path)
    for f in stale - set(written):
        if os.path.exists(f):
            os.unlink(f)
    return written
