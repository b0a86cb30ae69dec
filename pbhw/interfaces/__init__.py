"""Device interfaces: one per device kind, served by a real driver or a MuJoCo-backed mock."""

from pbhw.interfaces.arm import Arm
from pbhw.interfaces.camera import ExposureSettings, RgbCamera, RgbdCamera
from pbhw.interfaces.device import Device, requires_connection
from pbhw.interfaces.sensor_board import BoardInfo, FingerLed, LedPattern, RewardSensors, SensorBoard

__all__ = [
    "Arm",
    "BoardInfo",
    "Device",
    "ExposureSettings",
    "FingerLed",
    "LedPattern",
    "RewardSensors",
    "RgbCamera",
    "RgbdCamera",
    "SensorBoard",
    "requires_connection",
]
