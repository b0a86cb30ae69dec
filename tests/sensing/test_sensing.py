"""The assembled sensing pipeline against the simulator's truth (pbhw sensing check), and
the blending state's layout and ablation masks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pbhw.errors import ConfigError
from pbhw.evaluation.sensing_check import sensing_check
from pbhw.sensing.blending_state import ENTRIES, SIZES, AblationMask, BlendingState, Entry


def test_sensing_check_on_the_cap_meets_the_truth() -> None:
    """Scripted approach and touch on open_cap: no LED frame mislabelled, every frame exposed
    across an edge flagged, p_c within 2 px of the skin's centre of pressure whenever touching
    (a flat contact: MuJoCo's contact polygon has the same centre) and never reported with
    nothing within 1 cm, detectors on their ground-truth boxes."""
    f = sensing_check("open_cap", seed=0, print_fn=lambda _: None)
    assert f["led_frames"] > 100 and f["led_mislabelled_frames"] == 0
    assert f["led_mixed_flagged"] == f["led_mixed_frames"] > 0
    assert f["contact_frames"] >= 10 and f["contact_missed_frames"] == 0
    assert f["contact_err_px_max"] <= 2.0 and f["contact_truth_vs_mujoco_mean_px_median"] <= 1.0
    assert f["free_frames"] >= 10 and f["contact_false_positive_frames"] == 0
    for cam in ("finger", "fixed"):
        assert f[f"detector_{cam}_far_centre_err_px_median"] <= 3.0
        assert f[f"detector_{cam}_far_iou_median"] >= 0.7
        assert f[f"detector_{cam}_far_false_frames"] == 0
    assert f["triangulation_far_err_mm_median"] <= 5.0 and f["triangulations"] > 100


@pytest.mark.parametrize("task", ["turn_dial", "turn_breaker"])
def test_sensing_check_contact_position_on_tilted_parts(task: str) -> None:
    """The dial fin and the breaker rocker meet the flat skin along a tilted line: p_c within
    2 px of the skin's centre of pressure in every touching frame, none with nothing within
    1 cm, and MuJoCo's contact points on the ray-cast surface where it meets the skin (a
    shorter approach than the full check, to keep the test fast)."""
    f = sensing_check(task, seed=0, approach_s=2.5, hold_s=0.5, print_fn=lambda _: None)
    assert f["contact_frames"] >= 8 and f["contact_missed_frames"] == 0
    assert f["contact_err_px_max"] <= 2.0
    assert f["free_frames"] >= 10 and f["contact_false_positive_frames"] == 0
    assert f["contact_mujoco_points_gap_mm_max"] <= 0.1


def _state() -> BlendingState:
    entries = {name: Entry(np.arange(1, SIZES[name] + 1, dtype=float), 0.01, valid=name != "p_c") for name in ENTRIES}
    return BlendingState(time_s=1.0, entries=entries)


def test_vector_layout_and_masks() -> None:
    """Entries in order with their validity flags; a masked or invalid entry is zeroed with
    its flag, so the layout never changes."""
    s = _state()
    v = s.vector()
    assert v.shape == (BlendingState.size(),) == (sum(SIZES.values()) + len(ENTRIES),)
    flags = v[-len(ENTRIES) :]
    assert flags.tolist() == [0.0 if n == "p_c" else 1.0 for n in ENTRIES]
    masked = s.vector(AblationMask.parse("-b^r,-f_c"))
    offsets = np.cumsum([0] + [SIZES[n] for n in ENTRIES])
    for i, name in enumerate(ENTRIES):
        part = masked[offsets[i] : offsets[i + 1]]
        if name in ("b_n", "f_c", "p_c"):
            assert not part.any()
        else:
            np.testing.assert_array_equal(part, s[name].value)


def test_ablation_mask_names() -> None:
    assert AblationMask.parse("all").enabled == frozenset(ENTRIES)
    assert AblationMask.parse("b^f,d^r").enabled == {"b_f", "d_n"}
    assert str(AblationMask.parse("-p_c")) == "b^f,b^r,f_c,d^f,d^r"
    with pytest.raises(ConfigError, match="unknown entry 'x'"):
        AblationMask.parse("x")
    with pytest.raises(ConfigError, match="not both"):
        AblationMask.parse("b^f,-p_c")
    assert math.isinf(BlendingState(0.0)["f_c"].age_s)


def test_breaker_meets_the_sensing_targets() -> None:
    """The breaker, the smallest object (issue 25, item 15): the finger camera finds the
    housing down to the touch and the fixed camera the red mark as the finger covers it, the
    fixed camera's housing box takes in the strip of its top seen past the rocker, so the far
    triangulation is within 5 mm of the truth's; every detector, tracking
    and p_c target of :data:`~pbhw.evaluation.sensing_check.TARGETS` met on a shorter approach than the
    full check's (the processing-time benchmark aside)."""
    f = sensing_check("turn_breaker", seed=0, approach_s=2.5, hold_s=0.5, print_fn=lambda _: None)
    assert f["triangulation_far_err_mm_median"] <= 5.0
    for cam in ("finger", "fixed"):
        for plane in ("far", "near"):
            assert f[f"detector_{cam}_{plane}_centre_err_px_median"] <= 1.0, (cam, plane)
            assert f[f"detector_{cam}_{plane}_missed_unlit_fraction"] <= 0.05, (cam, plane)
    from pbhw.evaluation.sensing_check import TARGETS, check_targets

    assert {t.figure for t in TARGETS} <= set(f)  # every target names a figure the check makes
    failed = [
        (r.target.figure, r.value, r.target.op, r.bound)
        for r in check_targets(f)
        if not r.passed and not r.target.benchmark and r.target.figure != "contact_frames"
    ]
    assert not failed, failed


def test_targets_score_pass_and_fail() -> None:
    """A target passes on its bound, fails beyond it or on a missing / NaN figure; a bound may
    be another figure; the CLI takes --task all."""
    from pbhw.cli.main import build_parser
    from pbhw.evaluation.sensing_check import Target, all_targets_met, check_targets

    le = Target("x_mm", "<=", 5.0, "")
    assert le.passed({"x_mm": 5.0}) and not le.passed({"x_mm": 5.01})
    assert not le.passed({"x_mm": math.nan}) and not le.passed({})
    eq = Target("flagged", "==", "mixed", "")
    assert eq.passed({"flagged": 3.0, "mixed": 3.0}) and not eq.passed({"flagged": 2.0, "mixed": 3.0})
    results = check_targets({"triangulation_far_err_mm_median": 8.3})
    far = next(r for r in results if r.target.figure == "triangulation_far_err_mm_median")
    assert far.value == 8.3 and far.bound == 5.0 and not far.passed
    figures = {r.target.figure: r.bound for r in results if r.target.op != ">="} | {"led_mixed_frames": 0.0}
    figures |= {r.target.figure: r.bound for r in results if r.target.op == ">="}
    figures["led_mixed_flagged"] = 0.0
    assert all_targets_met({"t": figures})
    assert all_targets_met({"t": figures | {"frame_processing_ms_median": 9.0}})  # a benchmark
    assert not all_targets_met({"t": figures | {"contact_err_px_max": 2.5}})
    assert build_parser().parse_args(["sensing", "check", "--task", "all"]).task == "all"
