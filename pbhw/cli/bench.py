"""Benchmarks of the inner loop, the closed-loop simulation and rendering.

Figures are medians and tail percentiles over many repetitions, each with a baseline measured
in the same run (bare Pinocchio calls, bare ``mj_step``), because the machine is shared and
noisy: compare ratios, not absolute numbers across runs. Keys name the figure and its unit.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import mujoco
import numpy as np
import pinocchio as pin

from pbhw.control.osc import CartesianAccelerationController
from pbhw.control.osc_kernel import pd_acceleration
from pbhw.control.realtime import realtime_loop
from pbhw.control.safety import SafetyLayer
from pbhw.rig import Rig, open_rig

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
# SCHED_FIFO priority of the measured inner loop, as libfranka's control thread runs (the
# bare-Pinocchio baseline runs at the same priority, inside the same block).
RT_PRIORITY = 80


def _percentiles_us(samples_s: list[float], prefix: str) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e6
    return {
        f"{prefix}_us_median": float(np.median(a)),
        f"{prefix}_us_p99": float(np.percentile(a, 99)),
        f"{prefix}_us_p999": float(np.percentile(a, 99.9)),
    }


def _hold_loop(rig: Rig) -> Callable[[], tuple[float, float, float]]:
    """One tick of the inner loop holding the current pose; returns (t_read, t_ctrl, t_end)."""
    cfg, arm, kin = rig.config, rig.arm, rig.kinematics
    state = arm.read_state()
    safety = SafetyLayer(cfg.safety, kin)
    ctrl = CartesianAccelerationController(kin, cfg.control, state.q, state.O_T_EE[:3, :3])
    target = state.O_T_EE[:3, 3].copy()
    kp, kd = cfg.control.reach_kp_per_s2, cfg.control.reach_kd_per_s
    arm.write_torque(state.tau_J_d)
    clock = time.perf_counter

    def tick() -> tuple[float, float, float]:
        t0 = clock()
        s = arm.read_state()
        t1 = clock()
        dyn = kin.compute(s.q, s.dq)
        a = pd_acceleration(target, dyn.O_T_EE, dyn.J, s.dq, kp, kd)  # the policy's stand-in
        cmd = ctrl.compute(s, a, dyn)
        arm.write_torque(safety.filter(s, cmd.tau_Nm, dynamics=dyn).tau_Nm)
        t2 = clock()
        return t0, t1, t2

    return tick


def bench_control(ticks: int = 20000, task: str = "open_cap") -> dict[str, float]:
    """Inner-loop tick: read state -> OSC -> safety -> write, against the bare Pinocchio calls
    the tick needs (computeAllTerms, frame placement, frame Jacobian and its time variation)."""
    with open_rig("sim", task=task, seed=0) as rig:
        # The inner loop alone: no camera renders in the ticks (on the bench they run in
        # another process).
        rig.finger_camera.close()
        rig.fixed_camera.close()
        tick = _hold_loop(rig)
        for _ in range(500):
            tick()
        compute, full, bare = [0.0] * ticks, [0.0] * ticks, [0.0] * ticks
        kin = rig.kinematics
        model, data, fid = kin.model, kin.data, kin.ee_id
        dq = np.full(7, 0.1)
        # Both loops under the same process settings (GC paused, SCHED_FIFO when permitted).
        with realtime_loop(fifo_priority=RT_PRIORITY) as got_rt:
            for i in range(ticks):
                t0, t1, t2 = tick()
                compute[i] = t2 - t1
                full[i] = t2 - t0
            q = rig.arm.read_state().q
            for i in range(ticks):
                t0 = time.perf_counter()
                pin.computeAllTerms(model, data, q, dq)
                pin.updateFramePlacement(model, data, fid)
                pin.getFrameJacobian(model, data, fid, _LWA)
                pin.getFrameJacobianTimeVariation(model, data, fid, _LWA)
                bare[i] = time.perf_counter() - t0
            # The machine's own jitter: a fixed NumPy workload of about the tick's length.
            # Its tail (interrupts, the hypervisor) bounds what any tick here can reach.
            jitter = [0.0] * ticks
            A, v = np.full((7, 7), 0.1), np.ones(7)
            for i in range(ticks):
                t0 = time.perf_counter()
                x = v
                for _ in range(20):
                    x = A @ x
                    x /= np.abs(x).max()
                jitter[i] = time.perf_counter() - t0
    out = _percentiles_us(compute, "tick")
    out.update(_percentiles_us(full, "tick_with_sim_step"))
    out.update(_percentiles_us(bare, "bare_pinocchio"))
    out["tick_to_bare_pinocchio_ratio"] = out["tick_us_median"] / out["bare_pinocchio_us_median"]
    out.update(_percentiles_us(jitter, "jitter_baseline"))
    out["tick_p999_to_jitter_baseline_p999_ratio"] = out["tick_us_p999"] / out["jitter_baseline_us_p999"]
    out["realtime_priority"] = float(got_rt)
    out["ticks"] = float(ticks)
    return out


def bench_sim(seconds: float = 10.0, task: str = "open_cap") -> dict[str, float]:
    """Closed-loop simulation throughput (arm mock + OSC + safety, lockstep), with both cameras
    at their sim rates (every frame read) and without them, against bare ``mj_step`` on the
    same scene."""
    with open_rig("sim", task=task, seed=0) as rig:
        assert rig.world is not None
        tick = _hold_loop(rig)
        n = round(seconds / rig.arm.control_period_s)
        finger, fixed = rig.finger_camera, rig.fixed_camera
        with realtime_loop():
            t0 = time.perf_counter()
            for _ in range(n):
                tick()
                # Every frame read, as the sensing pipeline reads them (a mock renders a frame
                # when it is first read).
                finger.latest()
                fixed.latest_rgbd()
            with_cameras_s = time.perf_counter() - t0
        frames = finger.health().counters["frames"] + fixed.health().counters["frames"]
        # The same loop without rendering (what control and learning runs without images pay).
        rig.finger_camera.close()
        rig.fixed_camera.close()
        with realtime_loop():
            t0 = time.perf_counter()
            for _ in range(n):
                tick()
            loop_s = time.perf_counter() - t0
        world = rig.world
        t0 = time.perf_counter()
        for _ in range(n * world.substeps):
            mujoco.mj_step(world.model, world.data)
        bare_s = time.perf_counter() - t0
    sim_s = n * rig.arm.control_period_s
    return {
        "closed_loop_steps_per_s": n / loop_s,
        "closed_loop_real_time_factor": sim_s / loop_s,
        "bare_mj_step_steps_per_s": n / bare_s,
        "bare_mj_step_real_time_factor": sim_s / bare_s,
        "closed_loop_to_bare_ratio": bare_s / loop_s,
        "closed_loop_with_cameras_real_time_factor": sim_s / with_cameras_s,
        "camera_frames_per_simulated_s": frames / sim_s,
        "simulated_s": sim_s,
    }


def bench_render(frames: int = 200, task: str = "open_cap") -> dict[str, float]:
    """Render time per 320x240 camera frame (finger RGB, fixed RGB and depth)."""
    from pbhw.sim.render_bench import render_benchmark

    return render_benchmark(task=task, frames=frames)


def bench_breakdown(task: str = "open_cap", method: str = "blend-state") -> dict[str, float]:
    """One sim trial's wall time per simulated second, split by component (physics, mock
    devices, kinematics, control, safety, rendering, noise, sensing, policy, logging, other)."""
    from pbhw.evaluation.trial_dispatch import quiet_safety_log
    from pbhw.sim.loop_breakdown import trial_breakdown

    quiet_safety_log()
    return trial_breakdown(task=task, method=method)


BENCHMARKS: dict[str, Callable[..., dict[str, float]]] = {
    "control": bench_control,
    "sim": bench_sim,
    "render": bench_render,
    "breakdown": bench_breakdown,
}
