"""Reaching Cartesian targets: each approached along a minimum-jerk path (smooth from rest to
rest, so the torque never needs more than the 1 Nm/tick the arm allows) and then held, tracked
by the operational-space controller through the safety layer; the final position error and the
orientation drift are measured on the arm's own state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pbhw.control.osc import CartesianAccelerationController
from pbhw.control.safety import SafetyLayer
from pbhw.control.trajectory import min_jerk, rotation_angle_deg
from pbhw.samples import FloatArray, RobotState

if TYPE_CHECKING:
    from pbhw.rig import Rig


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
