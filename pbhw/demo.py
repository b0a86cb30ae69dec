"""The closed-loop reaching demo: Cartesian targets in the start cube, tracked by the
operational-space controller through the safety layer, with tracking figures.

Each target is approached along a minimum-jerk path (smooth from rest to rest, so the torque
never needs more than the 1 Nm/tick the arm allows) and then held; the final position error
and the orientation drift are measured on the arm's own state.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pbhw.osc import CartesianAccelerationController
from pbhw.realtime import realtime_loop
from pbhw.rig import Rig
from pbhw.safety import SafetyLayer
from pbhw.samples import FloatArray, RobotState
from pbhw.workspace import R_O_EE_DOWN, sample_in_cube, start_configuration


@dataclass(frozen=True)
class ReachResult:
    """Tracking figures of one target.

    Attributes:
        target_m: The target (3,).
        final_error_mm: |p - target| at the end of the hold.
        max_tracking_error_mm: Largest deviation from the min-jerk path while moving.
        orientation_drift_deg: Largest angle between the held and the actual orientation.
        interventions: Safety intervention ticks during this target.
        duration_s: Simulated (or bench) time spent on it.
    """

    target_m: FloatArray
    final_error_mm: float
    max_tracking_error_mm: float
    orientation_drift_deg: float
    interventions: int
    duration_s: float


def min_jerk(p0: FloatArray, p1: FloatArray, T_s: float, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position, velocity, acceleration of the minimum-jerk path p0 -> p1 over T_s at t_s."""
    s = min(max(t_s / T_s, 0.0), 1.0)
    pos = 10 * s**3 - 15 * s**4 + 6 * s**5
    vel = (30 * s**2 - 60 * s**3 + 30 * s**4) / T_s
    acc = (60 * s - 180 * s**2 + 120 * s**3) / T_s**2
    d = p1 - p0
    return p0 + pos * d, vel * d, acc * d


def rotation_angle_deg(R_a: FloatArray, R_b: FloatArray) -> float:
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def reach_targets(
    rig: Rig,
    targets_m: FloatArray,
    *,
    move_s: float = 1.5,
    hold_s: float = 1.0,
    on_tick: Callable[[RobotState], None] | None = None,
) -> list[ReachResult]:
    """Track each target in turn from the current pose; returns one result per target."""
    cfg = rig.config
    arm, kin = rig.arm, rig.kinematics
    safety = SafetyLayer(cfg.safety, kin)
    state = arm.read_state()
    ctrl = CartesianAccelerationController(kin, cfg.control, q_posture_rad=state.q, R_ref=state.O_T_EE[:3, :3])
    assert ctrl.R_ref is not None
    R_ref = ctrl.R_ref
    kp, kd = cfg.control.reach_kp_per_s2, cfg.control.reach_kd_per_s
    dt = arm.control_period_s
    results = []
    arm.write_torque(state.tau_J_d)
    for target in np.asarray(targets_m, dtype=float):
        start = state.O_T_EE[:3, 3].copy()
        t0 = state.time
        n_ticks = round((move_s + hold_s) / dt)
        before = sum(safety.counts.values())
        max_track = 0.0
        drift = 0.0
        for _ in range(n_ticks):
            state = arm.read_state()
            if on_tick is not None:
                on_tick(state)
            dyn = kin.compute(state.q, state.dq)
            p, v = dyn.O_T_EE[:3, 3], dyn.J[:3] @ state.dq
            p_ref, v_ref, a_ref = min_jerk(start, target, move_s, state.time - t0)
            a = a_ref + kp * (p_ref - p) + kd * (v_ref - v)
            cmd = ctrl.compute(state, a, dyn)
            result = safety.filter(state, cmd.tau_Nm, dynamics=dyn)
            arm.write_torque(result.tau_Nm)
            max_track = max(max_track, float(np.linalg.norm(p_ref - p)))
            drift = max(drift, rotation_angle_deg(R_ref, dyn.O_T_EE[:3, :3]))
        results.append(
            ReachResult(
                target_m=target,
                final_error_mm=float(np.linalg.norm(state.O_T_EE[:3, 3] - target)) * 1e3,
                max_tracking_error_mm=max_track * 1e3,
                orientation_drift_deg=drift,
                interventions=sum(safety.counts.values()) - before,
                duration_s=state.time - t0,
            )
        )
    return results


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
