"""Object detection: the colour-cue far/near detectors against the simulator's ground truth on
both cameras, all three tasks and several arm poses; bad input; timing; config parsing; the
learned detector (training, beating a trivial baseline, checkpoints).

Tolerance of the colour detectors: box centre within ``CENTRE_TOL_PX`` = 3 px of the
ground-truth box and IoU >= 0.7. The renders have hard edges (no multisampling), so where the
cue and the segmentation agree the boxes are identical; they differ by one-to-few-pixel
slivers: a face whose shading crosses a threshold, parts thinner than the opening kernel, an
edge seen past an occluder. Each moves one box edge by at most ~5 px, the centre by half of
that. 3 px is 1 % of the 320 px image width: ~1.4 cm at the fixed camera's ~1 m, ~2.5 mm for
the finger camera at 10 cm.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from pbhw.control.kinematics import ArmKinematics
from pbhw.errors import ConfigError
from pbhw.rig_config import RigConfig, default_config_path, load_rig_config
from pbhw.sensing.color_cue_detector import ColorCueDetector, ColorCueParams, HsvRange
from pbhw.sensing.detection import PLANES, BoundingBox
from pbhw.sensing.learned_detector import BoxNetMeta, LearnedDetector, train_box_net
from pbhw.sensing.task_cues import DEFAULT_CUES, color_detectors, cue_params_from_dict
from pbhw.sim.ground_truth import GroundTruthView, SegmentationRenderer, place_fingertip, site_position_m
from pbhw.sim.world import SimWorld
from pbhw.tasks import TASKS

CENTRE_TOL_PX = 3.0
IOU_MIN = 0.7
VISIBLE_MIN_PX = 40  # a part showing at least this many pixels must be detected
MIN_PIECE_PX = 4  # ground-truth slivers below this are not part of a box (see ground_truth)
NOISE_STD = 2.0  # the rig's default camera pixel noise, 8-bit counts
W_PX, H_PX = 320, 240
CAMERAS = ("finger_cam", "fixed_cam")

# Fingertip offsets from the task's contact site (base frame, m) and object angle (rad).
POSES: tuple[tuple[tuple[float, float, float], float], ...] = (
    ((0.0, 0.0, 0.04), 0.0),
    ((0.0, 0.0, 0.08), 0.0),
    ((0.03, 0.02, 0.12), 0.0),
    ((-0.04, -0.03, 0.20), 0.0),
    ((0.0, 0.05, 0.30), 0.0),
    ((0.06, -0.06, 0.15), 0.0),
    ((-0.08, 0.04, 0.25), 0.0),
    ((0.0, 0.0, 0.10), 0.3),  # object joint moved (cap lifted, dial turned, rocker on)
)
AWAY_M = (0.30, 0.45, 0.25)  # fingertip where the finger camera sees no object


@dataclasses.dataclass
class Case:
    task: str
    pose: int
    view: GroundTruthView


def _config(task: str) -> RigConfig:
    return load_rig_config(default_config_path("sim")).replace(task=task)


@pytest.fixture(scope="module")
def cases(kinematics: ArmKinematics) -> Iterator[list[Case]]:
    rng = np.random.default_rng(7)
    out: list[Case] = []
    renderers: list[SegmentationRenderer] = []
    for task in TASKS:
        world = SimWorld(_config(task))
        cams = [SegmentationRenderer(world, c, W_PX, H_PX, min_piece_px=MIN_PIECE_PX) for c in CAMERAS]
        renderers += cams
        contact = site_position_m(world, world.task.contact_site)
        targets = [(contact + np.array(off), angle) for off, angle in POSES] + [(np.array(AWAY_M), 0.0)]
        for k, (p, angle) in enumerate(targets):
            place_fingertip(world, kinematics, p, angle)
            out += [Case(task, k, cam.capture(NOISE_STD, rng)) for cam in cams]
    yield out
    for r in renderers:
        r.close()


def test_colour_detectors_match_ground_truth(cases: list[Case]) -> None:
    errors: dict[tuple[str, str, str], list[float]] = {}
    ious: dict[tuple[str, str, str], list[float]] = {}
    checked = {task: 0 for task in TASKS}
    failures = []
    for case in cases:
        dets = color_detectors(case.task)
        for plane in PLANES:
            gt = case.view.boxes[plane]
            box = getattr(dets, plane).detect(case.view.rgb)
            visible = case.view.visible_px[plane]
            where = f"{case.task} pose {case.pose} {case.view.camera} {plane} (visible {visible} px)"
            if visible == 0:
                if box is not None:
                    failures.append(f"{where}: detected {box} but the part is not in view")
                continue
            assert gt is not None or visible < VISIBLE_MIN_PX
            if visible >= VISIBLE_MIN_PX:
                assert gt is not None
                checked[case.task] += 1
                if box is None:
                    failures.append(f"{where}: missed {gt}")
                    continue
                key = (case.task, case.view.camera, plane)
                errors.setdefault(key, []).append(box.centre_error_px(gt))
                ious.setdefault(key, []).append(box.iou(gt))
                if box.centre_error_px(gt) > CENTRE_TOL_PX or box.iou(gt) < IOU_MIN:
                    failures.append(f"{where}: {box} vs truth {gt}")
            elif box is not None and gt is not None and box.centre_error_px(gt) > CENTRE_TOL_PX:
                # Marginal (a few pixels): a miss is fine, a detection must still be right.
                failures.append(f"{where}: marginal part detected off target: {box} vs {gt}")
    print("\ncolour detector error vs ground truth (centre px median/max, IoU min, n):")
    for key in sorted(errors):
        e, i = errors[key], ious[key]
        print(f"  {'/'.join(key):34s} {statistics.median(e):5.2f} / {max(e):5.2f}  IoU {min(i):.3f}  n={len(e)}")
    assert not failures, "\n".join(failures)
    # Not vacuous: both planes, both cameras, every task have checked cases.
    assert all(n >= 12 for n in checked.values()), checked
    for task in TASKS:
        for plane in PLANES:
            assert (task, "finger_cam", plane) in errors
        assert (task, "fixed_cam", "far") in errors


def test_not_in_view_gives_none(cases: list[Case]) -> None:
    away = [c for c in cases if c.pose == len(POSES) and c.view.camera == "finger_cam"]
    assert len(away) == len(TASKS)
    for case in away:
        assert case.view.visible_px == {"far": 0, "near": 0}, case.task
        dets = color_detectors(case.task)
        assert dets.far.detect(case.view.rgb) is None
        assert dets.near.detect(case.view.rgb) is None
        assert dets.far.counters["not_found"] == 1


def test_dial_fin_from_the_fixed_camera(cases: list[Case]) -> None:
    """The fin is on the panel's robot side, mostly hidden from the fixed camera (behind the
    panel): where too little of it shows, the near detector reports nothing rather than a
    wrong box; where it shows, its box is on the fin."""
    for case in cases:
        if case.task == "turn_dial" and case.view.camera == "fixed_cam":
            box = color_detectors("turn_dial").near.detect(case.view.rgb)
            ref = case.view.boxes["near"]
            if case.view.visible_px["near"] < VISIBLE_MIN_PX:
                assert box is None or (ref is not None and box.centre_error_px(ref) <= 3.0)
            else:
                assert box is not None and ref is not None and box.centre_error_px(ref) <= 3.0


def _bad_inputs() -> dict[str, object]:
    rng = np.random.default_rng(3)
    img = np.zeros((H_PX, W_PX, 3), np.uint8)
    return {
        "black": img,
        "saturated": np.full((H_PX, W_PX, 3), 255, np.uint8),
        "saturated_noisy": np.clip(255 - rng.integers(0, 4, (H_PX, W_PX, 3)), 0, 255).astype(np.uint8),
        "garbage_0": rng.integers(0, 256, (H_PX, W_PX, 3), dtype=np.uint8),
        "garbage_1": rng.integers(0, 256, (H_PX, W_PX, 3), dtype=np.uint8),
        "garbage_blocks": np.kron(rng.integers(0, 256, (H_PX // 2, W_PX // 2, 3)), np.ones((2, 2, 1))).astype(np.uint8),
        "grey": np.full((H_PX, W_PX, 3), 128, np.uint8),
        "float32": img.astype(np.float32) + 100.0,
        "float_nan": np.full((H_PX, W_PX, 3), np.nan),
        "gray_2d": np.full((H_PX, W_PX), 120, np.uint8),
        "rgba": np.full((H_PX, W_PX, 4), 120, np.uint8),
        "empty": np.zeros((0, 0, 3), np.uint8),
        "tiny": np.full((4, 4, 3), 120, np.uint8),
        "none": None,
        "list": [[1, 2, 3]],
        "int16": np.full((H_PX, W_PX, 3), 120, np.int16),
    }


@pytest.mark.parametrize("task", TASKS)
def test_bad_input_gives_none_and_is_counted(task: str) -> None:
    dets = color_detectors(task)
    inputs = _bad_inputs()
    for plane in PLANES:
        det = getattr(dets, plane)
        for name, image in inputs.items():
            assert det.detect(image) is None, f"{task}/{plane}: {name}"
        c = det.counters
        assert c["calls"] == len(inputs)
        assert c["detections"] == 0 and c["errors"] == 0
        assert c["dark"] == 1
        assert c["saturated"] == 2
        assert c["invalid_input"] == 9
        assert sum(c[k] for k in ("not_found", "invalid_input", "dark", "saturated")) == len(inputs)


def test_internal_failure_is_counted_not_raised() -> None:
    class Broken(ColorCueDetector):
        def _detect(self, rgb: np.ndarray) -> BoundingBox | None:
            raise RuntimeError("boom")

    det = Broken(ColorCueParams())
    assert det.detect(np.full((H_PX, W_PX, 3), 100, np.uint8)) is None
    assert det.counters["errors"] == 1


def test_read_only_and_strided_frames(cases: list[Case]) -> None:
    case = next(c for c in cases if c.task == "turn_dial" and c.view.camera == "finger_cam" and c.pose == 2)
    det = color_detectors("turn_dial").far
    ref = det.detect(case.view.rgb)
    assert ref is not None
    frozen = case.view.rgb.copy()
    frozen.flags.writeable = False  # the camera mocks deliver read-only frames
    assert det.detect(frozen) == ref
    flipped = det.detect(case.view.rgb[:, ::-1])  # a strided view
    assert flipped is not None
    assert flipped.cx_px == pytest.approx(W_PX - 1 - ref.cx_px)


def test_synthetic_box_is_exact() -> None:
    """A painted rectangle: the box convention (pixel centres, inclusive extents) end to end."""
    img = np.full((H_PX, W_PX, 3), (200, 170, 130), np.uint8)  # table colour
    img[50:70, 100:131] = (200, 20, 15)  # red, rows 50..69, cols 100..130
    box = color_detectors("open_cap").far.detect(img)
    assert box == BoundingBox(cx_px=115.0, cy_px=59.5, w_px=31.0, h_px=20.0, score=1.0)
    assert box.as_array().tolist() == [115.0, 59.5, 31.0, 20.0]
    assert box.iou(box) == 1.0
    assert box.iou(dataclasses.replace(box, cx_px=115.0 + 31.0)) == 0.0


def test_detection_time_benchmark(cases: list[Case]) -> None:
    """Benchmark (printed, not asserted): median ms per detection at 320x240 on this machine."""
    print("\ncolour detector time per 320x240 frame (median / p90 ms, 200 runs):")
    for task in TASKS:
        for cam in CAMERAS:
            view = next(c.view for c in cases if c.task == task and c.view.camera == cam and c.pose == 2)
            for plane in PLANES:
                det = getattr(color_detectors(task), plane)
                for _ in range(20):
                    det.detect(view.rgb)
                times = []
                for _ in range(200):
                    t0 = time.perf_counter()
                    det.detect(view.rgb)
                    times.append((time.perf_counter() - t0) * 1e3)
                times.sort()
                print(f"  {task:12s} {cam:10s} {plane:4s} {statistics.median(times):.3f} / {times[179]:.3f}")


# -- parameters and config ------------------------------------------------------------------
def test_hsv_range_wraps_and_validates() -> None:
    red = HsvRange(340.0, 20.0, 100, 255, 50, 255)
    assert len(red.opencv_bounds()) == 2
    assert len(HsvRange(200.0, 240.0).opencv_bounds()) == 1
    with pytest.raises(ConfigError, match="sat_min"):
        HsvRange(sat_min=200, sat_max=100)
    with pytest.raises(ConfigError, match="out of range"):
        ColorCueDetector(ColorCueParams(open_px=99))


def test_cue_params_from_config_table() -> None:
    params = cue_params_from_dict("turn_breaker", "far", {"open_px": 5, "cue": {"val_min": 100}})
    default = DEFAULT_CUES["turn_breaker"].far
    assert params.open_px == 5
    assert params.cue.val_min == 100
    assert params.cue.sat_max == default.cue.sat_max
    assert params.require == default.require
    assert cue_params_from_dict("open_cap", "near", {}) == DEFAULT_CUES["open_cap"].near
    with pytest.raises(ConfigError, match=r"detection\.near\.open_pix"):
        cue_params_from_dict("open_cap", "near", {"open_pix": 3})
    with pytest.raises(ConfigError, match=r"detection\.far\.cue\.hue_min_deg"):
        cue_params_from_dict("open_cap", "far", {"cue": {"hue_min_deg": 400.0}})
    with pytest.raises(ConfigError, match="task"):
        cue_params_from_dict("juggle", "far", {})
    with pytest.raises(ConfigError, match="plane"):
        cue_params_from_dict("open_cap", "middle", {})


# -- learned detector -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def training_views(kinematics: ArmKinematics) -> Iterator[list[GroundTruthView]]:
    """Finger-camera renders of the bottle from 15-35 cm over a 24 cm square, plus a few with
    the bottle out of view."""
    world = SimWorld(_config("open_cap"))
    cam = SegmentationRenderer(world, "finger_cam", W_PX, H_PX, min_piece_px=MIN_PIECE_PX)
    centre = site_position_m(world, world.task.target_site)
    rng = np.random.default_rng(11)
    views = []
    for i in range(72):
        if i % 9 == 8:
            p = np.array(AWAY_M) + rng.uniform(-0.03, 0.03, 3)
        else:
            p = centre + np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.12, 0.12), rng.uniform(0.15, 0.35)])
        place_fingertip(world, kinematics, p)
        views.append(cam.capture(NOISE_STD, rng))
    cam.close()
    yield views


def test_learned_detector_beats_trivial_baseline(training_views: list[GroundTruthView], tmp_path: Path) -> None:
    torch.set_num_threads(1)
    train, test = training_views[:54], training_views[54:]
    meta = BoxNetMeta(task="open_cap", plane="far", image_width_px=W_PX, image_height_px=H_PX)
    det, report = train_box_net(
        [v.rgb for v in train], [v.boxes["far"] for v in train], meta, time_budget_s=7.0, max_epochs=80, seed=0
    )
    # Trivial baseline: always the mean training box.
    pos = [b for b in (v.boxes["far"] for v in train) if b is not None]
    mean_c = np.mean([[b.cx_px, b.cy_px] for b in pos], axis=0)
    err, base = [], []
    absent_ok = absent = 0
    for v in test:
        gt = v.boxes["far"]
        box = det.detect(v.rgb)
        if gt is None:
            absent += 1
            absent_ok += box is None
            continue
        base.append(float(np.hypot(gt.cx_px - mean_c[0], gt.cy_px - mean_c[1])))
        err.append(box.centre_error_px(gt) if box is not None else float("inf"))
    print(
        f"\nlearned detector: {report.steps} steps in {report.wall_s:.1f} s; centre error median "
        f"{np.median(err):.1f} px vs mean-box baseline {np.median(base):.1f} px; absent {absent_ok}/{absent} right"
    )
    assert absent >= 1 and len(err) >= 10
    assert np.median(err) < 0.6 * np.median(base)

    # Checkpoint round trip: same boxes after save/load with weights_only=True.
    path = det.save(tmp_path / "open_cap_far.pt")
    loaded = LearnedDetector.load(path, task="open_cap", plane="far", image_size_px=(W_PX, H_PX))
    for v in test[:4]:
        assert loaded.detect(v.rgb) == det.detect(v.rgb)
    # The interface's guarantees: unusable frames give None, a wrong image size too, and
    # nothing raises. (Random pixels and flat grey are out of distribution for a few seconds
    # of training: they get a box or not, but never an exception.)
    for name, image in _bad_inputs().items():
        box = loaded.detect(image)
        assert box is None or name.startswith(("garbage", "grey")), name
    assert loaded.detect(np.full((120, 160, 3), 100, np.uint8)) is None
    assert loaded.counters["errors"] == 0

    with pytest.raises(ConfigError, match="trained for task"):
        LearnedDetector.load(path, task="turn_dial", plane="far", image_size_px=(W_PX, H_PX))
    with pytest.raises(ConfigError, match="trained for plane"):
        LearnedDetector.load(path, task="open_cap", plane="near", image_size_px=(W_PX, H_PX))
    with pytest.raises(ConfigError, match="trained for image size"):
        LearnedDetector.load(path, task="open_cap", plane="far", image_size_px=(640, 480))


def test_learned_checkpoint_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        LearnedDetector.load(tmp_path / "missing.pt", task="open_cap", plane="far", image_size_px=(W_PX, H_PX))
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ConfigError, match="cannot read"):
        LearnedDetector.load(junk, task="open_cap", plane="far", image_size_px=(W_PX, H_PX))
    other = tmp_path / "other.pt"
    torch.save({"format": "something.else"}, other)
    with pytest.raises(ConfigError, match=r"not a pbhw\.box_net"):
        LearnedDetector.load(other, task="open_cap", plane="far", image_size_px=(W_PX, H_PX))


def test_breaker_parts_on_both_cameras_down_to_the_touch(kinematics: ArmKinematics) -> None:
    """The breaker is the smallest object: its red mark shows 5-10 px to the fixed camera (a
    2 px corner once the finger covers it), its housing's top a 3 px strip past the rocker,
    and at the touch the rocker fills the finger camera's view with the housing left as two
    corner strips. Every part is found on both cameras from 6 cm down to 3 mm above the touch,
    its box centre within 1.5 px of the truth (a pixel at the fixed camera's distance is
    millimetres of triangulation error), its IoU >= 0.7 where it shows at least 40 px."""
    world = SimWorld(_config("turn_breaker"))
    cams = [SegmentationRenderer(world, c, W_PX, H_PX) for c in CAMERAS]
    rng = np.random.default_rng(11)
    contact = site_position_m(world, world.task.contact_site)
    failures = []
    try:
        for dz in (0.06, 0.012, 0.008, 0.003):
            place_fingertip(world, kinematics, contact + np.array([0.0, 0.0, dz]))
            for cam in cams:
                view = cam.capture(NOISE_STD, rng)
                dets = color_detectors("turn_breaker")
                for plane in PLANES:
                    gt, box = view.boxes[plane], getattr(dets, plane).detect(view.rgb)
                    assert gt is not None and view.visible_px[plane] >= 4
                    # (IoU means little for a sliver of a few pixels, partly seen through the skin.)
                    small = view.visible_px[plane] < VISIBLE_MIN_PX
                    if box is None or box.centre_error_px(gt) > 1.5 or (box.iou(gt) < IOU_MIN and not small):
                        failures.append(f"{dz * 1e3:.0f} mm {view.camera} {plane}: {box} vs truth {gt}")
    finally:
        for cam in cams:
            cam.close()
    assert not failures, "\n".join(failures)


def test_breaker_cue_scale_fields_are_checked() -> None:
    with pytest.raises(ConfigError, match="require_margin_fraction"):
        cue_params_from_dict("turn_breaker", "far", {"require_margin_fraction": -0.1})
    with pytest.raises(ConfigError, match="reconstruct"):
        cue_params_from_dict("turn_breaker", "far", {"reconstruct": "yes"})
    p = cue_params_from_dict("turn_breaker", "far", {"require_margin_fraction": 0.5})
    assert p.require_margin_fraction == 0.5 and p.require_join and p.reconstruct
