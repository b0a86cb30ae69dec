"""``pbhw demo``: the closed-loop reaching demo. Seeded Cartesian targets in the start cube,
reached by :func:`pbhw.control.reach.reach_targets`, with a table of tracking figures."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from pbhw.control.reach import ReachResult, reach_targets
from pbhw.control.realtime import realtime_loop
from pbhw.control.workspace import R_O_EE_DOWN, sample_in_cube, start_configuration
from pbhw.rig import Rig


def run_demo(rig: Rig, n_targets: int = 4, print_fn: Callable[[str], None] = print) -> list[ReachResult]:
    """Start at a seeded pose in the start cube, reach ``n_targets`` seeded targets in it,
    and print a table of tracking figures."""
    cfg = rig.config
    rng = np.random.default_rng(cfg.seed)
    _, q0 = start_configuration(cfg, rig.kinematics, rng)
    if rig.world is not None:
        rig.world.reset(q0)
    targets = sample_in_cube(np.array(cfg.start_cube_center_m), cfg.start_cube_size_m, rng, n_targets)
    wall0 = time.perf_counter()
    with realtime_loop():
        results = reach_targets(rig, targets)
    wall = time.perf_counter() - wall0
    sim_s = sum(r.duration_s for r in results)
    print_fn(
        f"pbhw reach demo: {cfg.kind} rig, task scene {cfg.task}, seed {cfg.seed}, "
        f"orientation held at finger-down {np.round(R_O_EE_DOWN.diagonal(), 0).tolist()}"
    )
    print_fn(f"{'target [m]':>26} {'final err [mm]':>15} {'max track [mm]':>15} {'drift [deg]':>12} {'safety':>7}")
    for r in results:
        print_fn(
            f"{np.array2string(r.target_m, precision=3):>26} {r.final_error_mm:15.3f} "
            f"{r.max_tracking_error_mm:15.2f} {r.orientation_drift_deg:12.3f} {r.interventions:7d}"
        )
    print_fn(
        f"worst final error {max(r.final_error_mm for r in results):.3f} mm, worst drift "
        f"{max(r.orientation_drift_deg for r in results):.3f} deg, safety interventions "
        f"{sum(r.interventions for r in results)}; {sim_s:.1f} s simulated in {wall:.1f} s wall "
        f"({sim_s / wall:.1f}x real time)"
    )
    return results
