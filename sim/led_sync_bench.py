"""LED frame labelling on the sim rig, as a benchmark: ``seconds`` of finger-camera frames with
timing jitter, labelled by :mod:`pbhw.sensing.led_sync` and scored against the mock's ground
truth. ``python -m pbhw.sim.led_sync_bench --seconds 60``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from pbhw.samples import ImageSample, LedEdge
from pbhw.sensing.led_sync import ClockMap, FrameLabel, LabelledFrame, LedTimeline, label_frames

if TYPE_CHECKING:
    from pbhw.rig_config import BoardConfig, RigConfig
    from pbhw.sim.mock_board import MockSensorBoard
    from pbhw.sim.mock_camera import MockRgbCamera
    from pbhw.sim.world import SimWorld


def sim_benchmark(
    seconds: float = 60.0,
    jitter_frac: float = 0.2,
    seed: int = 0,
    task: str = "open_cap",
    estimate_map: bool = True,
) -> dict[str, Any]:
    """Label ``seconds`` of sim finger-camera frames with ``jitter_frac`` timing jitter on the
    LED half periods and the frame intervals, against the mock's ground truth.

    The finger rests on a surface (the table) so the frames' brightness carries the LED
    phase. Returns counts (``frames``, ``on``, ``off``, ``mixed``, ``mislabelled``,
    ``mixed_flagged`` / ``mixed_truth``, ``unknown``, ``inconsistent``), the clock-map
    error, and wall time.
    """
    from pbhw.sim.mock_board import MockSensorBoard
    from pbhw.sim.mock_camera import MockRgbCamera

    config, world = _world_resting_on_table(jitter_frac, seed, task)
    board = MockSensorBoard(world, config.board)
    camera = MockRgbCamera(world, config.finger_camera, "finger_cam", "finger_camera")
    t_wall = time.perf_counter()
    frames, truth, edges = _record_blinking(world, camera, board, config.board, seconds)
    wall_s = time.perf_counter() - t_wall
    given = ClockMap(config.board.clock_offset_s, config.board.clock_drift_ppm)
    t_label = time.perf_counter()
    labelled, phase = label_frames(frames, edges, None if estimate_map else given)
    label_s = time.perf_counter() - t_label
    timeline = LedTimeline(None)
    timeline.add_edges(edges)
    est = timeline.clock_map
    map_err_s = 0.0 if est is None else abs(est.to_host_s(edges[-1].time) - given.to_host_s(edges[-1].time))
    return {
        "seconds_s": seconds,
        "jitter_frac": jitter_frac,
        "frames": len(labelled),
        **_score_labels(labelled, truth),
        "phase_contrast_counts": phase.contrast_counts,
        "phase_significant": phase.significant,
        "clock_map_error_s": map_err_s,
        "sim_wall_s": wall_s,
        "label_wall_s": label_s,
    }


def _world_resting_on_table(jitter_frac: float, seed: int, task: str) -> tuple[RigConfig, SimWorld]:
    """The sim rig's config with ``jitter_frac`` on frames and LED, and its world with the
    fingertip held 4 mm above the table (a tick hook pins the arm's joints there)."""
    import dataclasses

    from pbhw.control.kinematics import ArmKinematics
    from pbhw.control.workspace import R_O_EE_DOWN
    from pbhw.rig import resolve_config
    from pbhw.sim.scene import arm_xml_path
    from pbhw.sim.world import SimWorld

    base = resolve_config("sim", task=task, seed=seed)
    config = base.replace(
        finger_camera=dataclasses.replace(base.finger_camera, frame_jitter_frac=jitter_frac),
        board=dataclasses.replace(base.board, led_jitter_frac=jitter_frac),
    )
    world = SimWorld(config)
    kin = ArmKinematics(arm_xml_path())
    p_tip = np.array([0.35, -0.25, 0.004])  # 4 mm above the table top (z = 0)
    q = kin.inverse_kinematics(p_tip, R_O_EE_DOWN, world.data.qpos[world.arm_qpos_adr].copy())
    world.reset(q)
    q_pin = world.data.qpos.copy()

    def pin() -> None:
        world.data.qpos[:] = q_pin
        world.data.qvel[:] = 0.0

    world.add_tick_hook(pin)
    return config, world


def _record_blinking(
    world: SimWorld, camera: MockRgbCamera, board: MockSensorBoard, led: BoardConfig, seconds: float
) -> tuple[list[ImageSample], dict[int, float], list[LedEdge]]:
    """Blink the LED with ``led``'s period and duty for ``seconds`` [s] of sim time: the
    distinct frames, each frame's true lit fraction by ``seq`` (NaN if unknown), the edges."""
    from pbhw.interfaces import LedPattern

    frames: list[ImageSample] = []
    truth: dict[int, float] = {}
    with camera, board:  # camera first: the LED model must not depend on hook order
        board.set_led_pattern(LedPattern(period_s=led.led_period_s, duty=led.led_duty))
        edges: list[LedEdge] = []
        for _ in range(round(seconds / world.clock.tick_s)):
            world.step()
            f = camera.latest()
            if f is not None and (not frames or f.seq != frames[-1].seq):
                frames.append(f)
                fraction = camera.led_on_fraction(f.seq)
                truth[f.seq] = math.nan if fraction is None else fraction
        edges = board.led_edges()
        for _ in range(10):  # cover the last exposure
            world.step()
        edges += board.led_edges()
    return frames, truth, edges


def _score_labels(labelled: Sequence[LabelledFrame], truth: dict[int, float]) -> dict[str, int]:
    """Counts of each label, then ``mislabelled``, ``mixed_truth``, ``mixed_flagged`` and
    ``clean_not_labelled`` of the labelled frames against their true lit fractions."""
    counts = dict.fromkeys(("on", "off", "mixed", "unknown", "inconsistent"), 0)
    mislabelled = mixed_truth = mixed_flagged = clean_flagged = 0
    for lf in labelled:
        counts[lf.label.value] += 1
        f_true = truth[lf.seq]
        clean_true = f_true in (0.0, 1.0)
        if not clean_true:
            mixed_truth += 1
            mixed_flagged += lf.label is not FrameLabel.ON and lf.label is not FrameLabel.OFF
            mislabelled += lf.label in (FrameLabel.ON, FrameLabel.OFF)
        elif lf.label in (FrameLabel.ON, FrameLabel.OFF):
            mislabelled += (lf.label is FrameLabel.ON) != (f_true == 1.0)
        else:
            clean_flagged += 1
    return {
        **counts,
        "mislabelled": mislabelled,
        "mixed_truth": mixed_truth,
        "mixed_flagged": mixed_flagged,
        "clean_not_labelled": clean_flagged,
    }


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m pbhw.sim.led_sync_bench [--seconds S] [--jitter F] [--seed N] [--json PATH]``."""
    parser = argparse.ArgumentParser(description="LED labelling benchmark on the sim rig")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--jitter", type=float, default=0.2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    result = sim_benchmark(args.seconds, args.jitter, args.seed)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text + "\n")
    return 0 if result["mislabelled"] == 0 and result["mixed_flagged"] == result["mixed_truth"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
