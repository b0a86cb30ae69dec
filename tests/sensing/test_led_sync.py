"""LED labelling: every frame of a jittered sim run labelled right or flagged, the clock map,
lost edge reports, the brightness-phase check and the streaming labeller."""

from __future__ import annotations

import math

import pytest

from pbhw.samples import ImageSample, LedEdge
from pbhw.sensing.led_sync import (
    ClockMap,
    FrameLabel,
    LabelledFrame,
    LedSync,
    check_brightness_phase,
    estimate_clock_map,
    label_frames,
)
from pbhw.sim.led_sync_bench import sim_benchmark

SIM_SECONDS = 15.0  # the full 60 s: `python -m pbhw.sim.led_sync_bench --seconds 60` (about 20 s)


def test_jittered_sim_run_labels_every_frame_right_and_flags_every_mixed_one() -> None:
    result = sim_benchmark(seconds=SIM_SECONDS, jitter_frac=0.2, seed=1)
    print(result)
    assert result["frames"] >= 0.8 * 33 * SIM_SECONDS
    assert result["mislabelled"] == 0
    assert result["mixed_truth"] > 10 and result["mixed_flagged"] == result["mixed_truth"]
    assert result["clean_not_labelled"] == 0
    assert result["on"] > 0.3 * result["frames"] and result["off"] > 0.3 * result["frames"]
    assert result["phase_significant"] and result["inconsistent"] == 0
    assert result["clock_map_error_s"] < 1e-6


def test_a_given_clock_map_labels_the_same() -> None:
    assert sim_benchmark(seconds=2.0, jitter_frac=0.2, seed=2, estimate_map=False)["mislabelled"] == 0


def edges_at(times_host: list[float], m: ClockMap, first_on: bool = True, latency_s: float = 0.0) -> list[LedEdge]:
    return [
        LedEdge(time=m.to_board_s(t), host_time=t + latency_s * (k % 3), on=(k % 2 == 0) == first_on, seq=k)
        for k, t in enumerate(times_host)
    ]


def frame(seq: int, t: float, red: float = 0.0) -> ImageSample:
    import numpy as np

    rgb = np.full((8, 8, 3), red, np.uint8)
    return ImageSample(time=t, host_time=t, seq=seq, rgb=rgb, exposure_s=0.004)


def test_clock_map_is_estimated_through_transport_delays() -> None:
    true = ClockMap(offset_s=12.5, drift_ppm=30.0)
    edges = edges_at([0.03 * k for k in range(200)], true, latency_s=0.002)
    est = estimate_clock_map(edges)
    assert est.drift_ppm == pytest.approx(30.0, abs=1.0)
    assert est.to_host_s(edges[-1].time) == pytest.approx(true.to_host_s(edges[-1].time), abs=2e-5)
    with pytest.raises(ValueError):
        estimate_clock_map([])


def test_labels_on_off_mixed_and_unknown_from_timing() -> None:
    m = ClockMap(100.0, -50.0)
    edges = edges_at([0.0, 0.03, 0.06, 0.09], m)  # on 0-30 ms, off 30-60, on 60-90, off
    frames = [frame(0, -0.01), frame(1, 0.01), frame(2, 0.045), frame(3, 0.0605), frame(4, 0.075), frame(5, 0.2)]
    labels, _ = label_frames(frames, edges, m, check_phase=False)
    got = [lab.label for lab in labels]
    assert got == [
        FrameLabel.UNKNOWN,  # before the first edge
        FrameLabel.ON,
        FrameLabel.OFF,
        FrameLabel.MIXED,  # an edge at 60 ms inside [58.5, 62.5] ms
        FrameLabel.ON,
        FrameLabel.OFF,  # after the last edge, covered
    ]
    assert labels[3].on_fraction == pytest.approx(0.625)


def test_a_lost_edge_report_makes_frames_across_it_unknown() -> None:
    m = ClockMap(0.0, 0.0)
    edges = edges_at([0.0, 0.03, 0.06, 0.09], m)
    del edges[1]
    labels, _ = label_frames([frame(0, 0.045), frame(1, 0.075)], edges, m, check_phase=False)
    assert labels[0].label is FrameLabel.UNKNOWN and "lost" in labels[0].reason
    assert labels[1].label is FrameLabel.ON


def test_brightness_phase_flags_a_frame_that_contradicts_its_label() -> None:
    labels = [
        LabelledFrame(k, 0.03 * k, FrameLabel.ON if k % 2 == 0 else FrameLabel.OFF, 1.0, 100.0 if k % 2 == 0 else 50.0)
        for k in range(20)
    ]
    labels[7] = LabelledFrame(7, 0.21, FrameLabel.OFF, 0.0, 101.0)  # bright, yet "off"
    out, check = check_brightness_phase(labels)
    assert check.significant and not check.inverted
    assert [f.seq for f in out if f.label is FrameLabel.INCONSISTENT] == [7]
    flipped = [LabelledFrame(f.seq, f.time, f.label, f.on_fraction, 150.0 - f.mean_red) for f in labels]
    out, check = check_brightness_phase(flipped)
    assert check.inverted and all(f.label is FrameLabel.INCONSISTENT for f in out)
    flat = [LabelledFrame(f.seq, f.time, f.label, f.on_fraction, 80.0) for f in labels]
    out, check = check_brightness_phase(flat)
    assert not check.significant and [f.label for f in out] == [f.label for f in flat]


def test_streaming_labeller_waits_for_the_reports_to_cover_the_exposure() -> None:
    m = ClockMap(5.0, 0.0)
    sync = LedSync(m, report_latency_s=0.005)
    sync.add_edges(edges_at([0.0], m))
    sync.add_frame(frame(0, 0.01))
    assert sync.pop_labelled(now_s=0.013) == []  # exposure ends at 12 ms, reports may lag 5 ms
    sync.add_frame(frame(0, 0.01))  # a repeat is ignored
    out = sync.pop_labelled(now_s=0.02)
    assert [f.label for f in out] == [FrameLabel.ON]
    assert sync.pop_labelled(now_s=1.0) == []
    bad = ImageSample(time=math.nan, host_time=0.0, seq=1, rgb=None, exposure_s=0.004)  # type: ignore[arg-type]
    sync.add_frame(bad)
    assert [f.label for f in sync.pop_labelled(now_s=2.0)] in ([], [FrameLabel.UNKNOWN])
