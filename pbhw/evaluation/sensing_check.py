"""``pbhw sensing check``: the sensing pipeline against the simulator's ground truth.

The sim arm runs a scripted approach-and-touch: from 12 cm above the task's contact site down
onto it (minimum-jerk, through the OSC and the safety layer), then holds the touch. Every
sensing step is compared with the truth the simulator knows:

* detector boxes against boxes from a segmentation render (centre error, IoU, misses and
  false detections) for both cameras and both planes;
* triangulation of the detected box centres against triangulation of the ground-truth box
  centres (the 3-D error the detectors cause), and the tracked g_obj against the same;
* LED labels against the true lit fraction of each frame's exposure;
* the contact position p_c of each LED-on frame, while MuJoCo reports the skin touching,
  against the skin's centre of pressure at that frame's instant (the definition both sides
  share, :mod:`pbhw.sensing.proximity`: surfaces within 1 mm of the skin weighted by the indentation,
  from MuJoCo ray casts through the finger camera's pixels, not the renderer), and p_c = None
  whenever nothing in view is within 1 cm of the skin. MuJoCo's own contact points are checked
  against the same ray-cast surface (they must lie where it meets the skin); their plain mean
  is reported beside the centre of pressure. (Their force-weighted mean is not the truth: on a
  flat contact the arm's orientation control decides how the load spreads over the corners,
  and on a line contact MuJoCo reports one or two points whose share of the force drifts with
  the solver; neither is visible to a camera.)
* host processing time per frame (detection + proximity, rendering excluded).

Every figure with a target is in :data:`TARGETS` (the bound and why); :func:`check_targets`
scores a run against them and :func:`sensing_checks` runs several tasks and prints the verdict
of every target per task (``pbhw sensing check --task all``).
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pbhw.control.osc import CartesianAccelerationController
from pbhw.control.realtime import realtime_loop
from pbhw.control.safety import SafetyLayer
from pbhw.control.trajectory import min_jerk
from pbhw.control.workspace import R_O_EE_DOWN
from pbhw.franka_constants import Q_READY_RAD
from pbhw.rig import open_rig
from pbhw.sensing.led_sync import FrameLabel
from pbhw.sensing.pipeline import PLANES, SensingPipeline
from pbhw.sensing.proximity import ProximityStatus
from pbhw.tasks import TASKS

CAMERAS = ("finger", "fixed")
NEAR_FIELD_M = 0.01  # p_c must be None when nothing is this close to the skin


@dataclass
class _Tally:
    centre_err_px: dict[str, list[float]] = field(default_factory=dict)
    iou: dict[str, list[float]] = field(default_factory=dict)
    missed: dict[str, int] = field(default_factory=dict)
    # Frames showing the part, and the misses among them, LED-lit finger frames left out
    # (the LED recolours what it lights; a lit frame is read by the proximity channel).
    shown_unlit: dict[str, int] = field(default_factory=dict)
    missed_unlit: dict[str, int] = field(default_factory=dict)
    false_detections: dict[str, int] = field(default_factory=dict)
    tri_err_mm: dict[str, list[float]] = field(default_factory=dict)
    track_err_mm: dict[str, list[float]] = field(default_factory=dict)
    contact_err_px: list[float] = field(default_factory=list)
    contact_truth_vs_mujoco_px: list[float] = field(default_factory=list)
    # Per finger frame seq: the near-field truth at its capture tick.
    near_truth: dict[int, _NearTruth] = field(default_factory=dict)
    contact_false_positive: int = 0
    contact_missed: int = 0
    contact_frames: int = 0
    free_frames: int = 0
    detect_ms: list[float] = field(default_factory=list)

    def add(self, bucket: dict[str, list[float]], key: str, value: float) -> None:
        bucket.setdefault(key, []).append(value)

    def count(self, bucket: dict[str, int], key: str) -> None:
        bucket[key] = bucket.get(key, 0) + 1


@dataclass(frozen=True)
class _NearTruth:
    """What the check keeps of a :class:`~pbhw.sim.ground_truth.ContactTruth`."""

    centre_px: np.ndarray | None  # the skin's centre of pressure while touching, else None
    nearest_m: float  # nearest surface in view from the skin plane
    mujoco_mean_px: np.ndarray | None  # plain mean of MuJoCo's skin contact points
    mujoco_gap_m: float  # largest ray-cast gap at MuJoCo's contact points (-inf: none)

    @classmethod
    def of(cls, truth: Any) -> _NearTruth:
        gaps = truth.mujoco_points_gap_m()
        return cls(
            centre_px=truth.centre_px,
            nearest_m=truth.nearest_m,
            mujoco_mean_px=truth.mujoco_px.mean(axis=0) if truth.touching else None,
            mujoco_gap_m=float(gaps.max()) if len(gaps) else -math.inf,
        )


def sensing_check(
    task: str = "open_cap",
    seed: int = 0,
    approach_s: float = 4.0,
    hold_s: float = 1.0,
    press_m: float = 0.004,
    print_fn: Callable[[str], None] = print,
) -> dict[str, float]:
    """Run the check; returns the figures (keys name the figure and its unit)."""
    from pbhw.sim.ground_truth import ContactTruthProbe, SegmentationRenderer, site_position_m
    from pbhw.sim.mock_camera import MockRgbCamera

    with open_rig("sim", task=task, seed=seed) as rig, tempfile.TemporaryDirectory() as calib:
        world, kin, cfg = rig.world, rig.kinematics, rig.config
        assert world is not None, "the sensing check needs the sim rig"
        finger_camera = rig.finger_camera
        assert isinstance(finger_camera, MockRgbCamera), "the sensing check needs the sim finger camera"
        contact = site_position_m(world, world.task.contact_site)
        start, end = contact + np.array([-0.02, 0.0, 0.12]), contact - np.array([0.0, 0.0, press_m])
        world.reset(kin.inverse_kinematics(start, R_O_EE_DOWN, Q_READY_RAD, q_posture=Q_READY_RAD))
        pipeline = SensingPipeline(rig, Path(calib))
        truth = {
            "finger": SegmentationRenderer(
                world, "finger_cam", cfg.finger_camera.width_px, cfg.finger_camera.height_px
            ),
            "fixed": SegmentationRenderer(world, "fixed_cam", cfg.fixed_camera.width_px, cfg.fixed_camera.height_px),
        }
        near_probe = ContactTruthProbe(world, "finger_cam", rig.finger_camera.intrinsics)
        state = rig.arm.read_state()
        ctrl = CartesianAccelerationController(kin, cfg.control, state.q, state.O_T_EE[:3, :3])
        safety = SafetyLayer(cfg.safety, kin)
        rig.arm.write_torque(state.tau_J_d)
        tally = _Tally()
        t0 = state.time
        seen = {"finger": -1, "fixed": -1}
        last_truth_seq = -1
        gt_boxes: dict[str, dict[str, Any]] = {}
        n_ticks = round((approach_s + hold_s) / rig.arm.control_period_s)
        wall0 = time.perf_counter()
        with realtime_loop():
            for _ in range(n_ticks):
                state = rig.arm.read_state()
                dyn = kin.compute(state.q, state.dq)
                p_ref, v_ref, a_ref = min_jerk(start, end, approach_s, state.time - t0)
                a = a_ref + 100.0 * (p_ref - dyn.O_T_EE[:3, 3]) + 20.0 * (v_ref - dyn.J[:3] @ state.dq)
                rig.arm.write_torque(safety.filter(state, ctrl.compute(state, a, dyn).tau_Nm, dynamics=dyn).tau_Nm)
                frame = rig.finger_camera.latest()
                if frame is not None and frame.seq > last_truth_seq:
                    # The truth at the frame's capture tick (the world is at that tick now);
                    # each on frame's p_c is scored against its own frame's truth (only clean
                    # on frames get a p_c, so only they need one).
                    last_truth_seq = frame.seq
                    if finger_camera.led_on_fraction(frame.seq) == 1.0:
                        tally.near_truth[frame.seq] = _NearTruth.of(near_probe.capture())
                s_t = pipeline.update(state)
                _score_step(rig, pipeline, truth, seen, gt_boxes, s_t, tally)
        wall = time.perf_counter() - wall0
        for r in truth.values():
            r.close()
        finger = rig.finger_camera
        figures = _figures(pipeline, tally, finger)
        figures["wall_s"] = wall
        figures["object_angle_deg_final"] = float(np.degrees(world.object_angle_rad()))
    _print_table(task, figures, print_fn)
    return figures


def _score_step(rig: Any, pipeline: SensingPipeline, truth: dict[str, Any], seen: dict[str, int],
                gt_boxes: dict[str, dict[str, Any]], s_t: Any, tally: _Tally) -> None:  # fmt: skip
    world = rig.world
    for cam, det in (("finger", pipeline._finger), ("fixed", pipeline._fixed)):
        if det.seq == seen[cam]:
            continue
        seen[cam] = det.seq
        renderer = truth[cam]
        renderer.update(world.data)
        gt = renderer.boxes()
        gt_boxes[cam] = gt
        lit = cam == "finger" and (rig.finger_camera.led_on_fraction(det.seq) or 0.0) > 0.0
        for plane in PLANES:
            key = f"{cam}_{plane}"
            box, ref = det.boxes[plane], gt[plane]
            if ref is not None and not lit:
                tally.count(tally.shown_unlit, key)
                if box is None:
                    tally.count(tally.missed_unlit, key)
            if ref is None and box is not None:
                tally.count(tally.false_detections, key)
            elif ref is not None and box is None:
                tally.count(tally.missed, key)
            elif ref is not None and box is not None:
                tally.add(tally.centre_err_px, key, box.centre_error_px(ref))
                tally.add(tally.iou, key, box.iou(ref))
        if cam == "finger":
            t = time.perf_counter()
            pipeline.detectors["finger"].far.detect(rig.finger_camera.latest().rgb)
            pipeline.detectors["finger"].near.detect(rig.finger_camera.latest().rgb)
            tally.detect_ms.append((time.perf_counter() - t) * 1e3)
        if cam == "fixed" and "finger" in gt_boxes:
            _score_triangulation(pipeline, gt_boxes, s_t, tally)


def _score_triangulation(
    pipeline: SensingPipeline, gt_boxes: dict[str, dict[str, Any]], s_t: Any, tally: _Tally
) -> None:
    a = pipeline._finger
    if a.q_rad is None:
        return
    for plane in PLANES:
        ga, gb = gt_boxes["finger"][plane], gt_boxes["fixed"][plane]
        result = pipeline.triangulation_results.get(plane)
        if ga is None or gb is None:
            continue
        ref = pipeline.triangulator.triangulate(np.array([ga.cx_px, ga.cy_px]), a.q_rad, np.array([gb.cx_px, gb.cy_px]))
        if not ref.accepted:
            continue
        if result is not None and result.accepted:
            tally.add(tally.tri_err_mm, plane, float(np.linalg.norm(result.p_base_m - ref.p_base_m)) * 1e3)
        g = s_t.g_obj_f_m if plane == "far" else s_t.g_obj_n_m
        if g is not None:
            tally.add(tally.track_err_mm, plane, float(np.linalg.norm(g - ref.p_base_m)) * 1e3)


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def _figures(pipeline: SensingPipeline, tally: _Tally, finger: Any) -> dict[str, float]:
    out: dict[str, float] = {}
    for cam in CAMERAS:
        for plane in PLANES:
            key = f"{cam}_{plane}"
            out[f"detector_{key}_centre_err_px_median"] = _median(tally.centre_err_px.get(key, []))
            out[f"detector_{key}_iou_median"] = _median(tally.iou.get(key, []))
            out[f"detector_{key}_missed_frames"] = float(tally.missed.get(key, 0))
            shown = tally.shown_unlit.get(key, 0)
            out[f"detector_{key}_missed_unlit_fraction"] = tally.missed_unlit.get(key, 0) / shown if shown else 0.0
            out[f"detector_{key}_false_frames"] = float(tally.false_detections.get(key, 0))
    for plane in PLANES:
        out[f"triangulation_{plane}_err_mm_median"] = _median(tally.tri_err_mm.get(plane, []))
        out[f"track_{plane}_err_mm_median"] = _median(tally.track_err_mm.get(plane, []))
    for r in pipeline.proximity_results:
        if r.seq not in tally.near_truth or r.status is ProximityStatus.BAD_INPUT:
            continue
        near = tally.near_truth[r.seq]
        if near.centre_px is not None:
            tally.contact_frames += 1
            uv = near.centre_px
            if r.p_c is not None:
                tally.contact_err_px.append(float(np.hypot(r.p_c[0] - uv[0], r.p_c[1] - uv[1])))
            else:
                tally.contact_missed += 1
            if near.mujoco_mean_px is not None:
                tally.contact_truth_vs_mujoco_px.append(float(np.hypot(*(uv - near.mujoco_mean_px))))
        elif near.nearest_m > NEAR_FIELD_M:
            tally.free_frames += 1
            tally.contact_false_positive += r.p_c is not None
    mislabelled = flagged = mixed_truth = labelled = 0
    for lf in pipeline.labels:
        frac = finger.led_on_fraction(lf.seq)
        if frac is None or lf.label is FrameLabel.UNKNOWN:
            continue
        labelled += 1
        true_label = FrameLabel.ON if frac >= 1.0 else FrameLabel.OFF if frac <= 0.0 else FrameLabel.MIXED
        mixed_truth += true_label is FrameLabel.MIXED
        flagged += lf.label is FrameLabel.MIXED and true_label is FrameLabel.MIXED
        if lf.label in (FrameLabel.ON, FrameLabel.OFF) and lf.label is not true_label:
            mislabelled += 1
    out.update(
        led_frames=float(labelled),
        led_mislabelled_frames=float(mislabelled),
        led_mixed_frames=float(mixed_truth),
        led_mixed_flagged=float(flagged),
        contact_frames=float(tally.contact_frames),
        contact_missed_frames=float(tally.contact_missed),
        contact_err_px_median=_median(tally.contact_err_px),
        contact_err_px_max=max(tally.contact_err_px) if tally.contact_err_px else float("nan"),
        contact_truth_vs_mujoco_mean_px_median=_median(tally.contact_truth_vs_mujoco_px),
        contact_mujoco_points_gap_mm_max=max(
            (t.mujoco_gap_m * 1e3 for t in tally.near_truth.values() if t.mujoco_mean_px is not None),
            default=float("nan"),
        ),
        free_frames=float(tally.free_frames),
        contact_false_positive_frames=float(tally.contact_false_positive),
        detect_ms_per_frame_median=_median(tally.detect_ms),
        proximity_ms_per_frame_median=_median([s * 1e3 for s in pipeline.proximity.process_s]),
        sensing_step_ms_median=_median([s * 1e3 for s in pipeline.process_s]),
        triangulations_rejected=float(pipeline.counters.triangulations_rejected),
        triangulations=float(pipeline.counters.triangulations),
    )
    out["triangulations_accepted"] = out["triangulations"] - out["triangulations_rejected"]
    out["frame_processing_ms_median"] = out["detect_ms_per_frame_median"] + out["proximity_ms_per_frame_median"]
    return out


def _print_table(task: str, figures: dict[str, float], print_fn: Callable[[str], None]) -> None:
    print_fn(f"pbhw sensing check: task {task}, scripted approach-and-touch against the simulator's truth")
    width = max(len(k) for k in figures)
    for key, value in figures.items():
        print_fn(f"  {key:<{width}}  {value:10.3f}")


# -- targets --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Target:
    """A bound on one figure of the check.

    Attributes:
        figure: Key of the figure in :func:`sensing_check`'s result.
        op: "<=", ">=" or "==".
        bound: The bound: a number, or the key of another figure (e.g. every mixed frame flagged).
        why: Where the bound comes from.
        benchmark: A property of the machine and its load (a timing), not of the pipeline's
            results: scored and printed, but not part of :func:`all_targets_met`.
    """

    figure: str
    op: str
    bound: float | str
    why: str
    benchmark: bool = False

    def bound_value(self, figures: dict[str, float]) -> float:
        """The bound for a run's ``figures`` (NaN when it names a figure the run lacks)."""
        return figures.get(self.bound, math.nan) if isinstance(self.bound, str) else float(self.bound)

    def passed(self, figures: dict[str, float]) -> bool:
        """Whether ``figures`` meets the bound (a missing or NaN figure does not)."""
        value, bound = figures.get(self.figure, math.nan), self.bound_value(figures)
        if self.op == "<=":
            return value <= bound
        if self.op == ">=":
            return value >= bound
        return value == bound


def _detector_targets() -> tuple[Target, ...]:
    out: list[Target] = []
    for cam in CAMERAS:
        for plane in PLANES:
            key = f"detector_{cam}_{plane}"
            out += [
                Target(
                    f"{key}_centre_err_px_median", "<=", 3.0, "1 % of the image width (tests/sensing/test_detection.py)"
                ),
                Target(f"{key}_iou_median", ">=", 0.7, "tests/sensing/test_detection.py"),
                Target(f"{key}_false_frames", "==", 0.0, "never a box where the part is not in view"),
                Target(
                    f"{key}_missed_unlit_fraction",
                    "<=",
                    0.05,
                    "the track coasts through a rare miss; LED-lit finger frames are read by the proximity channel",
                ),
            ]
    return tuple(out)


TARGETS: tuple[Target, ...] = (
    *_detector_targets(),
    Target("triangulation_far_err_mm_median", "<=", 5.0, "issue 3: median 3-D error <= 5 mm"),
    Target("triangulation_near_err_mm_median", "<=", 5.0, "issue 3: median 3-D error <= 5 mm"),
    Target("track_far_err_mm_median", "<=", 5.0, "the track no worse than the triangulation target"),
    Target("track_near_err_mm_median", "<=", 5.0, "the track no worse than the triangulation target"),
    Target("triangulations_accepted", ">=", 100.0, "enough scored pairs that the medians mean something"),
    Target("led_mislabelled_frames", "==", 0.0, "issue 3: every frame labelled correctly"),
    Target("led_mixed_flagged", "==", "led_mixed_frames", "issue 3: frames exposed across an edge flagged"),
    Target("contact_err_px_max", "<=", 2.0, "issue 3: p_c within 2 px of the truth while touching"),
    Target("contact_frames", ">=", 10.0, "enough touching frames to score"),
    Target("contact_missed_frames", "==", 0.0, "a p_c in every touching frame"),
    Target("free_frames", ">=", 10.0, "enough frames with nothing within 1 cm to score"),
    Target("contact_false_positive_frames", "==", 0.0, "issue 3: p_c None with nothing within 1 cm"),
    Target("contact_mujoco_points_gap_mm_max", "<=", 0.1, "MuJoCo's contacts on the ray-cast surface"),
    Target("frame_processing_ms_median", "<=", 2.0, "issue 3: detection + proximity <= 2 ms a frame", benchmark=True),
)
"""The check's targets, the same for every task."""


@dataclass(frozen=True)
class TargetResult:
    """One target scored on one run."""

    target: Target
    value: float
    bound: float
    passed: bool


def check_targets(figures: dict[str, float]) -> list[TargetResult]:
    """Every target of :data:`TARGETS` scored on one run's ``figures``."""
    return [
        TargetResult(t, figures.get(t.figure, math.nan), t.bound_value(figures), t.passed(figures)) for t in TARGETS
    ]


def sensing_checks(
    tasks: str | tuple[str, ...] = "all", seed: int = 0, print_fn: Callable[[str], None] = print
) -> dict[str, dict[str, float]]:
    """Run the check on ``tasks`` ("all": every task) and print each run's figures and the
    verdict of every target; returns the figures per task."""
    names = TASKS if tasks == "all" else (tasks,) if isinstance(tasks, str) else tasks
    out: dict[str, dict[str, float]] = {}
    for task in names:
        out[task] = sensing_check(task=task, seed=seed, print_fn=print_fn)
    print_fn("")
    print_fn(f"sensing targets (seed {seed}): value, bound, verdict")
    width = max(len(t.figure) for t in TARGETS)
    for task, figures in out.items():
        results = check_targets(figures)
        scored = [r for r in results if not r.target.benchmark]
        met = sum(r.passed for r in scored)
        bench = [r for r in results if r.target.benchmark]
        print_fn(
            f"  {task}: {met} of {len(scored)} targets met; benchmarks {sum(r.passed for r in bench)} of {len(bench)}"
        )
        for r in results:
            verdict = "pass" if r.passed else "FAIL"
            verdict += " (benchmark: the machine and its load)" if r.target.benchmark else ""
            print_fn(f"    {r.target.figure:<{width}}  {r.value:10.3f} {r.target.op} {r.bound:8.3f}  {verdict}")
    return out


def all_targets_met(figures_by_task: dict[str, dict[str, float]]) -> bool:
    """Whether every task met every target (benchmarks aside)."""
    return all(
        r.passed for figures in figures_by_task.values() for r in check_targets(figures) if not r.target.benchmark
    )
