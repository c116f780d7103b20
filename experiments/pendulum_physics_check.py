"""Check SPEC section 2's pendulum physics note with a hand-made controller.

The controller is energy shaping (pump the pendulum's energy towards the energy of the upright rest state
with the largest power the torque limit allows) plus a gravity-compensated PD law near the top, torque
clipped to [-2, 2]. It knows the mode's physical parameters: it is a check of what is physically
reachable within the episode's action budget, not an agent. An episode succeeds when HAC's end-goal test
`within(project_end_goal(obs), [0, 0], end_goal_thresholds)` holds after any action.

Reported per mass: the success rate on `--n-starts` start states drawn with `env.reset` (seeded), and on a
deterministic grid of `--n-grid` start angles spanning [pi/4, 7pi/4] with thdot = 0 (the expected rate
without sampling noise). `--bound` also runs a gradient-based open-loop trajectory optimisation (Adam on
all 1000 torques, started from the controller's own actions) from the 50 kg grid starts near the edge of
the controller's success region, as a check that a better controller could not do much better.

    python experiments/pendulum_physics_check.py --n-starts 200 --seed 0 --bound

writes docs/results/pendulum_physics_check.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time

import jax
import numpy as np

from cohac_jax.bench.pendulum_physics import GAINS, check, grid_starts, open_loop_check, pumped_energy
from cohac_jax.envs.base import mode_params
from cohac_jax.envs.pendulum import Pendulum, wrap_angle

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "results")
RESULTS = os.path.normpath(os.path.join(RESULTS, "pendulum_physics_check.json"))


def _write_json(path: str, data: dict) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def _device() -> str:
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        name = platform.processor() or platform.machine()
        try:
            with open("/proc/cpuinfo") as f:
                name = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), name)
        except OSError:
            pass
        return f"cpu: {name} ({os.cpu_count()} cores)"
    return f"{dev.platform}: {dev.device_kind}"


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n-starts", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-grid", type=int, default=1000, help="deterministic start angles (0 to skip)")
    p.add_argument("--bound", action="store_true", help="also run the 50 kg open-loop optimisation check")
    p.add_argument("--out", default=RESULTS)
    args = p.parse_args(argv)
    t0 = time.time()
    env = Pendulum()
    res = check(env, args.n_starts, args.seed, args.n_grid)
    print(f"{args.n_starts} starts (seed {args.seed}), at most {env.max_actions} actions:")
    for mass, r in res.items():
        steps = r["mean_steps_to_success"]
        print(
            f"  mass {mass:>4} kg: {r['successes']}/{args.n_starts} ({100 * r['rate']:.1f}%)"
            + (f", mean steps to success {steps:.1f}" if steps is not None else "")
            + (f"; grid {r['grid_successes']}/{args.n_grid} ({100 * r['grid_rate']:.1f}%)" if args.n_grid else "")
        )
    data = {
        "n_starts": args.n_starts,
        "seed": args.seed,
        "max_actions": env.max_actions,
        "success": {m: r["rate"] for m, r in res.items()},
        "successes": {m: r["successes"] for m, r in res.items()},
        "mean_steps_to_success": {m: r["mean_steps_to_success"] for m, r in res.items()},
        "n_grid": args.n_grid,
        "grid_success": {m: r["grid_rate"] for m, r in res.items()} if args.n_grid else None,
        "three_mode_mean_success": float(np.mean([r["rate"] for r in res.values()])),
        "gains": {f"{m:g}": g._asdict() for m, g in GAINS.items()},
    }
    masses = [float(m) for m in env.mode_table("mass").mass]
    heavy_mode = int(np.argmax(masses))
    heavy = f"{masses[heavy_mode]:g}"
    if args.n_grid:
        theta = np.asarray(wrap_angle(grid_starts(args.n_grid).theta))
        ok = res[heavy]["grid_ok"]
        edge = np.abs(theta[ok]).max() if ok.any() else np.pi / 4
        data["grid_max_abs_theta0_success"] = {heavy: float(edge)}
        params = mode_params(env.mode_table("mass"), heavy_mode)
        mgl = float(params.mass * params.gravity * params.length)
        e_need = mgl * (np.cos(env.end_goal_thresholds[0]) - 1.0)
        e_max = np.asarray(pumped_energy(env, params, grid_starts(args.n_grid)))
        data["energy_check"] = {
            "mass": heavy,
            "energy_needed_J": e_need,
            "grid_rate_reaching_it": float((e_max >= e_need).mean()),
            "grid_rate_within_1J_of_it": float((e_max >= e_need - 1.0).mean()),
        }
        ec = data["energy_check"]
        print(
            f"  {heavy} kg energy check: bang-bang pumping reaches the {e_need:.2f} J the goal region needs"
            f" from {100 * ec['grid_rate_reaching_it']:.1f}% of grid starts"
            f" ({100 * ec['grid_rate_within_1J_of_it']:.1f}% within 1 J of it)"
        )
        if args.bound:
            near = np.abs(np.abs(theta) - edge) <= 0.1
            found = open_loop_check(env, heavy_mode, theta[near])
            extra = int((found & ~ok[near]).sum())
            lost = int((~found & ok[near]).sum())
            data["open_loop_check"] = {
                "mass": heavy,
                "starts_checked": int(near.sum()),
                "abs_theta0_range": [float(np.abs(theta[near]).min()), float(np.abs(theta[near]).max())],
                "controller_successes": int(ok[near].sum()),
                "optimised_successes": int(found.sum()),
                "extra_over_controller": extra,
                "grid_rate_best_found": float((ok.sum() + extra) / args.n_grid),
            }
            print(
                f"  open-loop optimisation from {int(near.sum())} {heavy} kg grid starts with |th0|"
                f" within 0.1 of the controller's edge {edge:.4f}: {int(found.sum())} succeed (controller"
                f" {int(ok[near].sum())}, {extra} extra, {lost} lost); best grid rate found"
                f" {100 * data['open_loop_check']['grid_rate_best_found']:.1f}%"
            )
    argv_used = sys.argv[1:] if argv is None else argv
    script = os.path.relpath(os.path.abspath(__file__), os.path.join(os.path.dirname(RESULTS), "..", ".."))
    data["command"] = " ".join(["python", script] + [shlex.quote(a) for a in argv_used])
    data["device"] = _device()
    data["wall_s"] = round(time.time() - t0, 1)
    _write_json(args.out, data)
    print(f"wrote {args.out}")
    return data


if __name__ == "__main__":
    main()
