"""What a camera calibration command stores in its file's ``quality`` and what its report
says agree: the same name means the same figure in both."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pbhw.calibration.camera_procedures import (
    CameraViewsCalibration,
    ProcedureOptions,
    calibration_quality,
    camera_setup,
    write_procedure_report,
)
from pbhw.calibration.intrinsics import IntrinsicsResult
from pbhw.samples import CameraIntrinsics


def _result() -> CameraViewsCalibration:
    k = CameraIntrinsics(320, 240, np.array([[277.0, 0, 160], [0, 277.0, 120], [0, 0, 1]]), np.zeros(5))
    fit = IntrinsicsResult(
        intrinsics=k,
        rms_px=0.2,
        per_view_rms_px={0: 0.1, 1: 0.2, 2: 0.15, 4: 0.18},
        rejected_rms_px={3: 2.5, 7: 3.1},
        std_fx_fy_cx_cy_px=(0.1, 0.1, 0.2, 0.2),
        T_optical_board={},
    )
    hand_eye = SimpleNamespace(
        intrinsics=k, rms_reprojection_px=0.21, method="park", spread_mm=0.3, spread_deg=0.05, methods={},
        quality=lambda: {"method": "park", "views_used": 4},
    )  # fmt: skip
    return CameraViewsCalibration(views=[], intrinsics_fit=fit, hand_eye=hand_eye)  # type: ignore[arg-type]


def _report_figure(path: Path, name: str) -> str:
    m = re.search(rf"^\| {name} \| (.*) \|$", path.read_text(), re.MULTILINE)
    assert m, f"{name} not in the report"
    return m.group(1)


@pytest.mark.parametrize("intrinsics_only", [True, False])
def test_views_rejected_is_a_count_in_the_file_and_in_the_report(tmp_path: Path, intrinsics_only: bool) -> None:
    """It was a dict of per-view errors in the JSON and a count in the report."""
    result = _result()
    quality = calibration_quality(result, intrinsics_only=intrinsics_only)
    fit_quality = quality if intrinsics_only else quality["intrinsics"]
    assert fit_quality["views_rejected"] == 2 and fit_quality["views_used"] == 4
    assert fit_quality["rejected_rms_px"] == {"3": 2.5, "7": 3.1}
    name = "intrinsics" if intrinsics_only else "handeye"
    report = write_procedure_report(ProcedureOptions(out=tmp_path), camera_setup("finger"), name, result, {})
    assert _report_figure(report, "views_rejected") == "2"
    assert _report_figure(report, "views_used") == "4"
