"""The sensing pipeline's triangulation with the calibrated parameters, over the workspace."""

from __future__ import annotations

from camera_calibration_runs import calibration_dir, camera_run
from rich.console import Console

from pbhw.calibration.triangulation_check import TriangulationCheckOptions, run_triangulation_check


def test_triangulation_with_calibrated_parameters(tmp_path) -> None:
    camera_run("finger")
    camera_run("fixed")
    options = TriangulationCheckOptions(calibration_dir=calibration_dir(), out=tmp_path, targets=8, seed=0)
    run = run_triangulation_check(options, console=Console(quiet=True))
    f = run.figures
    assert f["targets"] == 8 and f["triangulated"] >= 7, f
    assert f["median_error_mm"] <= 6.0, f
    assert run.report_path.exists() and run.plot_path.stat().st_size > 10_000 and run.json_path.exists()
    # The centroids themselves, with the true parameters, are as good: the error is the calibration's.
    assert f["median_error_true_params_mm"] <= 6.0
