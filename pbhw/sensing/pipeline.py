"""The sensing pipeline: every modality the primitives and the blending strategy feed on,
assembled into the blending state s_t at the configured rates (paper section III-C).

Per policy step, :meth:`SensingPipeline.update` takes the arm's state and

* at the force rate: f_c from ``tau_ext_hat_filtered`` through the end-effector Jacobian
  (:class:`~pbhw.control.force_estimation.ContactForceEstimator`);
* at the image rate: runs the far/near detectors on each new frame of both cameras, pairs a
  finger-camera detection with the fixed-camera one closest in time, triangulates it with the
  arm's joint positions at the finger frame's exposure (calibrated camera poses), and tracks
  g_obj^f / g_obj^n; labels the finger frames LED on/off from the board's edge reports and
  computes the contact position p_c from on frames against their off neighbours;
* returns s_t with d^f = g_obj^f - p_EE and d^n = g_obj^n - p_EE, every entry with its age and
  a validity flag (its sensor found nothing, is out of range, or its data is stale).

The same code runs on the sim and the bench rig: it sees only the device interfaces and the
calibration files. A device error (disconnect, stale frame) makes the affected entries
invalid and is counted; it never raises out of ``update``.
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pbhw.calibration.calibration_file import calibration_path
from pbhw.calibration.led_threshold_file import led_threshold_path, load_led_threshold
from pbhw.control.force_estimation import ContactForceEstimator
from pbhw.errors import DeviceError
from pbhw.interfaces import LedPattern
from pbhw.rig import Rig
from pbhw.samples import FloatArray, ImageSample, RobotState
from pbhw.sensing.blending_state import ENTRIES, BlendingState, Entry
from pbhw.sensing.detection import BoundingBox, DetectorPair
from pbhw.sensing.led_sync import LabelledFrame, LedSync
from pbhw.sensing.object_tracker import ObjectTracker, PlaneTrackers, TrackEstimate
from pbhw.sensing.proximity import ProximityConfig, ProximityResult, ProximityStatus, proximity_config_for_task
from pbhw.sensing.proximity_tracker import ProximityTracker
from pbhw.sensing.task_cues import color_detectors
from pbhw.sensing.triangulation import TriangulationResult, TwoViewTriangulator

PLANES = ("far", "near")

log = logging.getLogger(__name__)


@dataclass
class CameraDetections:
    """The newest detections of one camera."""

    seq: int = -1
    time_s: float = float("nan")
    boxes: dict[str, BoundingBox | None] = field(default_factory=lambda: dict.fromkeys(PLANES))
    q_rad: FloatArray | None = None  # arm joints at the frame's exposure (finger camera)


@dataclass
class SensingCounters:
    """What went wrong, by kind (all counted, none raised)."""

    frames_finger: int = 0
    frames_fixed: int = 0
    device_errors: int = 0
    triangulations: int = 0
    triangulations_rejected: int = 0
    unmatched_pairs: int = 0


def calibration_paths(directory: str | Path) -> tuple[Path, Path]:
    """The finger and fixed camera calibration files in ``directory``."""
    return calibration_path(directory, "finger_camera"), calibration_path(directory, "fixed_camera")


class SensingPipeline:
    """Builds s_t from a rig's devices and calibrations.

    Args:
        rig: The connected rig.
        calibration_dir: Folder with ``finger_camera.json`` and ``fixed_camera.json``. On the
            sim rig, a missing one is taken from the simulator's ground truth (logged and named
            in :attr:`calibration_filled`); the folder itself is only read, never written. On
            the bench both must exist (``pbhw calibrate``).
        proximity: Proximity parameters (default: the task's, ``proximity_config_for_task``).
            When ``calibration_dir`` holds the LED calibration
            (``finger_camera_led.json``, ``pbhw calibrate led``), its threshold, gain and blur
            replace these, and the finger camera's exposure, gain and white balance are locked
            to the ones it was measured with; without it the sim defaults stay.
    """

    def __init__(self, rig: Rig, calibration_dir: str | Path, proximity: ProximityConfig | None = None) -> None:
        self.rig = rig
        cfg = rig.config
        self.rates = cfg.sensing
        self._image_period_s = 1.0 / self.rates.images_Hz
        self._force_period_s = 1.0 / self.rates.force_Hz
        self._image_limit_s = self.rates.stale_after_periods * self._image_period_s
        # p_c is renewed once per LED period (an on frame needs off frames on both sides).
        self._p_c_limit_s = self.rates.stale_after_periods * max(self._image_period_s, 0.5 * cfg.board.led_period_s)
        finger_path, fixed_path = calibration_paths(calibration_dir)
        proximity = proximity if proximity is not None else proximity_config_for_task(cfg.task)
        led_path = led_threshold_path(calibration_dir)
        if led_path.exists():
            cam = cfg.finger_camera
            led = load_led_threshold(led_path, rig=cfg.kind, width_px=cam.width_px, height_px=cam.height_px)
            proximity = led.proximity_config(proximity)
            rig.finger_camera.lock_exposure(led.exposure)
        self.calibration_filled: tuple[str, ...] = ()
        """The camera calibration files missing from ``calibration_dir`` that this pipeline took
        from the sim's ground truth instead; empty when none (and on the bench)."""
        with tempfile.TemporaryDirectory(prefix="pbhw-truth-") as truth_dir:
            if rig.truth_calibrations is not None and not (finger_path.exists() and fixed_path.exists()):
                # The folder is the user's: it is read, never written (a run fingerprints its files).
                truth, method = rig.truth_calibrations(Path(truth_dir))
                filled = [p for p in (finger_path, fixed_path) if not p.exists()]
                finger_path = finger_path if finger_path.exists() else truth["finger_camera"]
                fixed_path = fixed_path if fixed_path.exists() else truth["fixed_camera"]
                self.calibration_filled = tuple(p.name for p in filled)
                for path in filled:
                    log.info("%s is missing: using the simulator's ground truth (method %s)", path, method)
            self.triangulator = TwoViewTriangulator.from_files(
                finger_path,
                fixed_path,
                rig.kinematics,
                rig=cfg.kind,
                finger_size_px=(cfg.finger_camera.width_px, cfg.finger_camera.height_px),
                fixed_size_px=(cfg.fixed_camera.width_px, cfg.fixed_camera.height_px),
            )
        self.detectors: dict[str, DetectorPair] = {
            "finger": color_detectors(cfg.task),
            "fixed": color_detectors(cfg.task),
        }
        # The LED blinks from the board's timer; its edges label the finger frames.
        board_cfg = cfg.board
        pattern = LedPattern(
            period_s=board_cfg.led_period_s, duty=board_cfg.led_duty, pseudo_random=board_cfg.led_pseudo_random
        )
        rig.board.set_led_pattern(pattern)
        self.trackers = PlaneTrackers.create()
        self.force = ContactForceEstimator(period_s=1.0 / self.rates.force_Hz)
        self.led = LedSync()
        self.proximity = ProximityTracker(proximity)
        self.counters = SensingCounters()
        self.process_s: deque[float] = deque(maxlen=10_000)  # host time per image step [s]
        self.labels: deque[LabelledFrame] = deque(maxlen=10_000)
        self.proximity_results: deque[ProximityResult] = deque(maxlen=10_000)
        self.triangulation_results: dict[str, TriangulationResult | None] = dict.fromkeys(PLANES)
        self._q_history: deque[tuple[float, FloatArray]] = deque(maxlen=2000)
        self._finger = CameraDetections()
        self._fixed = CameraDetections()
        self._f_c = Entry(np.zeros(3), float("inf"), False)
        self._f_c_time = -np.inf
        self._next_force_s = -np.inf
        self._next_image_s = -np.inf

    # -- helpers -----------------------------------------------------------------------------
    def _q_at(self, t_s: float) -> FloatArray | None:
        """Joint positions logged closest to ``t_s`` (None if none within 5 ms)."""
        best: tuple[float, FloatArray] | None = None
        for t, q in reversed(self._q_history):
            if best is None or abs(t - t_s) < abs(best[0] - t_s):
                best = (t, q)
            if t < t_s - 0.005:
                break
        if best is None or abs(best[0] - t_s) > 0.005:
            return None
        return best[1]

    def _read_frame(self, camera: str) -> ImageSample | None:
        device = self.rig.finger_camera if camera == "finger" else self.rig.fixed_camera
        try:
            return device.latest()
        except DeviceError:
            self.counters.device_errors += 1
            return None

    def _detect(self, camera: str, frame: ImageSample, q: FloatArray | None) -> CameraDetections:
        pair = self.detectors[camera]
        return CameraDetections(
            seq=frame.seq,
            time_s=frame.time,
            boxes={"far": pair.far.detect(frame.rgb), "near": pair.near.detect(frame.rgb)},
            q_rad=q,
        )

    def _image_step(self, now_s: float) -> None:
        t0 = time.perf_counter()
        frame = self._read_frame("finger")
        if frame is not None and frame.seq != self._finger.seq:
            self.counters.frames_finger += 1
            self._finger = self._detect("finger", frame, self._q_at(frame.time))
            self.led.add_frame(frame)
            self.proximity.add_frame(frame)
        fixed = self._read_frame("fixed")
        if fixed is not None and fixed.seq != self._fixed.seq:
            self.counters.frames_fixed += 1
            self._fixed = self._detect("fixed", fixed, None)
            self._triangulate(now_s)
        try:
            self.led.add_edges(self.rig.board.led_edges())
        except DeviceError:
            self.counters.device_errors += 1
        labelled = self.led.pop_labelled(now_s)
        self.labels.extend(labelled)
        self.proximity_results.extend(self.proximity.add_labels(labelled))
        self.process_s.append(time.perf_counter() - t0)

    def _triangulate(self, now_s: float) -> None:
        a, b = self._finger, self._fixed
        if a.q_rad is None or abs(a.time_s - b.time_s) > self.rates.match_tolerance_s:
            self.counters.unmatched_pairs += 1
            return
        for plane in PLANES:
            box_a, box_b = a.boxes[plane], b.boxes[plane]
            if box_a is None or box_b is None:
                self.triangulation_results[plane] = None
                continue
            result = self.triangulator.triangulate(
                np.array([box_a.cx_px, box_a.cy_px]), a.q_rad, np.array([box_b.cx_px, box_b.cy_px]), time_s=a.time_s
            )
            self.counters.triangulations += 1
            self.triangulation_results[plane] = result
            if not result.accepted:
                self.counters.triangulations_rejected += 1
                continue
            tracker: ObjectTracker = getattr(self.trackers, plane)
            tracker.update_from_triangulation(result, sigma_px=self.rates.box_noise_px)

    def _box_entry(self, box: BoundingBox | None, frame_time_s: float, now_s: float, limit_s: float) -> Entry:
        age = now_s - frame_time_s if np.isfinite(frame_time_s) else float("inf")
        if box is None:
            return Entry(np.zeros(4), age, False)
        return Entry(box.as_array()[:4], age, age <= limit_s)

    # -- the step ------------------------------------------------------------------------------
    def update(self, state: RobotState) -> BlendingState:
        """s_t at the time of ``state`` (call it every control tick or every policy step)."""
        now = state.time
        self._q_history.append((now, state.q))
        image_period, force_period = self._image_period_s, self._force_period_s
        if now >= self._next_force_s:
            self._next_force_s = now + force_period
            J = self.rig.kinematics.jacobian(state.q)
            f = self.force.update(J, state.tau_ext_hat_filtered)
            self._f_c_time = now
            self._f_c = Entry(f, 0.0, True)
        if now >= self._next_image_s:
            self._next_image_s = now + image_period
            self._image_step(now)

        image_limit = self._image_limit_s
        force_age = now - self._f_c_time
        entries = {
            "b_f": self._box_entry(self._finger.boxes["far"], self._finger.time_s, now, image_limit),
            "b_n": self._box_entry(self._finger.boxes["near"], self._finger.time_s, now, image_limit),
            "f_c": Entry(self._f_c.value, force_age, force_age <= self.rates.stale_after_periods * force_period),
        }
        prox = self.proximity.latest_at(now)
        p_age = now - prox.time if np.isfinite(prox.time) else float("inf")
        p_limit = self._p_c_limit_s
        if prox.p_c is not None:
            entries["p_c"] = Entry(np.array(prox.p_c), p_age, p_age <= p_limit)
        else:
            # No contact (or bad input): p_c is invalid, but "nothing near" is fresh information.
            entries["p_c"] = Entry(np.zeros(2), p_age, False)
        p_ee = state.O_T_EE[:3, 3]
        g: dict[str, TrackEstimate | None] = {}
        for plane, key in (("far", "d_f"), ("near", "d_n")):
            est = getattr(self.trackers, plane).estimate(now)
            g[plane] = est
            if est is None:
                entries[key] = Entry(np.zeros(3), float("inf"), False)
            else:
                entries[key] = Entry(est.p_base_m - p_ee, est.age_s, est.valid and est.age_s <= image_limit)
        assert set(entries) == set(ENTRIES)
        return BlendingState(
            time_s=now,
            entries=entries,
            g_obj_f_m=None if g["far"] is None else g["far"].p_base_m,
            g_obj_n_m=None if g["near"] is None else g["near"].p_base_m,
            p_ee_m=p_ee.copy(),
        )

    @property
    def contact_status(self) -> ProximityStatus:
        return self.proximity.latest.status
