"""Screen a cheaper main-job setting on one agent: the main preset with a shorter protocol, a few seeds.

    python experiments/main_job_screen.py cohac --out runs/scr --set hac.updates_per_episode=25 [--lrs 1e-3,3e-3]

`--episodes` (600), `--switch` (mode block, 150) and `--test-every` (75) replace the preset's; `--lrs` sets
actor and critic step size together (several: a population, one compiled program, every lr with every seed).
Prints mean test success per (lr setting, after episodes, mode) and the run's CPU and wall time; the tables
stay in --out (no checkpoints).
"""

from __future__ import annotations

import argparse
import json
import time

from cohac_jax.experiment import loop, presets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("agent")
    ap.add_argument("--out", required=True)
    ap.add_argument("--preset", default="main")
    ap.add_argument("--episodes", type=int, default=600)
    ap.add_argument("--switch", type=int, default=150)
    ap.add_argument("--test-every", type=int, default=75)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--lrs", default="1e-3")
    ap.add_argument("--set", action="append", default=[], help="SECTION.FIELD=VALUE (repeatable)")
    a = ap.parse_args()
    cfg = dict(presets.get(a.preset).runs)[a.agent]
    cfg = cfg.replace(
        seeds=tuple(range(a.seeds)),
        env=cfg.env.replace(switch_every=a.switch),
        protocol=cfg.protocol.replace(episodes=a.episodes, test_every=a.test_every),
    )
    cfg = presets.apply_overrides(cfg, a.set)
    lrs = [float(x) for x in a.lrs.split(",")]
    if len(lrs) > 1:
        cfg = cfg.replace(population=tuple({"hac.actor_lr": lr, "hac.critic_lr": lr} for lr in lrs))
    else:
        cfg = cfg.replace(hac=cfg.hac.replace(actor_lr=lrs[0], critic_lr=lrs[0]))
    t0, c0 = time.time(), time.process_time()
    r = loop.run(cfg, out=a.out, progress=False, checkpoint=False)
    t = r["tests"]
    keys = (["setting"] if "setting" in t else []) + ["after_episodes", "mode"]
    print(t.groupby(keys)["success"].mean().unstack("mode").round(2).to_string())
    rec = {"wall_s": round(time.time() - t0, 1), "cpu_s": round(time.process_time() - c0, 1), "lrs": lrs}
    print(json.dumps({**rec, "set": a.set, "load_end": open("/proc/loadavg").read().split()[0]}))


if __name__ == "__main__":
    main()
