"""Calibration procedures and the calibration file format (imported as ``pbhw.calibration``)."""
