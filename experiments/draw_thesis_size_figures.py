"""The thesis-size figures 5.3, 5.6, 5.9, 5.10 and 5.11 with the default detector beside the thesis's, drawn from
the committed GPU records (each agent from the record that ran it at thesis size):

    python experiments/draw_thesis_size_figures.py

into docs/figures/gpu_h200_2026-12-25/default_detector_grid/. The thesis detector's cohac, hac, ddpg, flat_cohac
and the torque-sign oracle: NVIDIA H100, 2026-12-16; fig5_9's thesis-detector cohac and fig5_11's oracle: NVIDIA
H100, 2026-12-25; the default detector's runs and fig5_9's oracle: NVIDIA H200, 2026-12-25. Figure 5.10's trace
is the default detector's (fig5_9 cohac_action).
"""

from __future__ import annotations

from cohac_jax import plots as P

R = "docs/results/"
T = R + "gpu_h200_2026-12-25/default_detector_grid/"
A = R + "gpu_h100_2026-12-16/fig5_3/fig5_3-"
M = R + "gpu_h100_2026-12-25/fig5_9_fig5_11/"
F = "docs/figures/gpu_h200_2026-12-25/default_detector_grid/"


def main() -> None:
    base = {k: A + k for k in ("cohac", "hac", "ddpg", "flat_cohac")} | {"cohac_action": T + "fig5_3/cohac_action"}
    P.fig_5_3(base, F + "fig5_3/fig_5_3.png")
    oracle2 = R + "gpu_h100_2026-12-16/fig5_3/fig5_6-oracle"
    P.fig_5_6(
        {"cohac": A + "cohac", "cohac_action": T + "fig5_3/cohac_action", "oracle": oracle2}, F + "fig5_3/fig_5_6.png"
    )
    masses = {"cohac": M + "fig5_9/cohac", "cohac_action": T + "fig5_9/cohac_action", "oracle": T + "fig5_9/oracle"}
    P.fig_5_9(masses, F + "fig5_9/fig_5_9.png")
    P.fig_5_10({"cohac": T + "fig5_9/cohac_action"}, F + "fig5_9/fig_5_10.png")  # the default's trace
    P.fig_5_11({"cohac_action": T + "fig5_11/cohac_action", "oracle": M + "fig5_11/oracle"}, F + "fig5_11/fig_5_11.png")


if __name__ == "__main__":
    main()
