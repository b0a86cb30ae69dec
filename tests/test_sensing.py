"""The assembled sensing pipeline against the simulator's truth (pbhw sensing check), and
the blending state's layout and ablation masks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pbhw.blending_state import ENTRIES, SIZES, AblationMask, BlendingState, Entry
from pbhw.errors import ConfigError
from pbhw.sensing_check import sensing_check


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
