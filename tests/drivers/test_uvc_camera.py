"""The UVC finger-camera driver: real OpenCV decoding of an MJPG stream (a file replayed
through the same capture code), and a TEST DOUBLE of ``cv2.VideoCapture`` for what needs a
V4L2 device: corrupted frames, the exposure/gain/white-balance controls, failing grabs."""

from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from pbhw.drivers.uvc_camera import V4L2_EXPOSURE_MANUAL, UvcCamera
from pbhw.errors import CalibrationError, DeviceDisconnectedError, DeviceError, InvalidCommandError, StaleDataError
from pbhw.interfaces import ExposureSettings

W, H = 320, 240


def write_mjpg(path: Path, n: int) -> list[tuple[int, int, int]]:
    """An MJPG AVI of ``n`` flat frames, frame k with RGB colour (40 + 20 k, 120, 200 - 20 k)."""
    out = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (W, H))
    assert out.isOpened()
    colours = []
    for k in range(n):
        rgb = (40 + 20 * k, 120, 200 - 20 * k)
        out.write(np.full((H, W, 3), rgb[::-1], np.uint8))  # the writer takes BGR
        colours.append(rgb)
    out.release()
    return colours


def test_mjpg_frames_arrive_decoded_in_rgb_with_timestamps(tmp_path: Path) -> None:
    colours = write_mjpg(tmp_path / "finger.avi", 5)
    cam = UvcCamera(str(tmp_path / "finger.avi"), W, H, 30.0, api_preference=cv2.CAP_FFMPEG)
    cam.reconnect_interval_s = 60.0  # the file's end is a failing source: do not replay it
    with cam:
        seen = [cam.wait_frame(-1, 5.0)]
        while seen[-1].seq < 4:
            seen.append(cam.wait_frame(seen[-1].seq, 5.0))
    by_seq = {s.seq: s for s in seen}
    last = by_seq[4]
    assert last.rgb.shape == (H, W, 3) and last.rgb.dtype == np.uint8
    np.testing.assert_allclose(last.rgb.reshape(-1, 3).mean(axis=0), colours[4], atol=3.0)  # RGB, not BGR
    assert all(a.host_time <= b.host_time for a, b in itertools.pairwise(seen))
    assert cam.counters["dropped"] == 0


class FakeCapture:
    """Test double of cv2.VideoCapture on a V4L2 camera: properties as set/get, frames from a
    script (``"ok"``, ``"corrupt"`` = retrieve fails, ``"short"`` = wrong size, ``"fail"`` =
    grab fails as when unplugged); after the script, ``grab`` blocks as a camera waiting for its
    next frame until released."""

    def __init__(self, script: list[str], stuck: set[int] | None = None) -> None:
        self.script = list(script)
        self.props: dict[int, float] = {cv2.CAP_PROP_FRAME_WIDTH: W, cv2.CAP_PROP_FRAME_HEIGHT: H}
        self.stuck = stuck or set()  # properties the camera ignores
        self.k = 0
        self.current = "ok"
        self.released = False
        self._release_event = threading.Event()

    def isOpened(self) -> bool:
        return True

    def set(self, prop: int, value: float) -> bool:
        if prop in self.stuck or prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            return False
        self.props[prop] = float(value)
        return True

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_POS_MSEC:
            return 1000.0 * (123.0 + self.k / 30.0)
        return self.props.get(prop, 0.0)

    def grab(self) -> bool:
        if not self.script:
            self._release_event.wait(0.1)
        self.current = self.script.pop(0) if self.script else "end"
        self.k += 1
        return self.current not in ("fail", "end")

    def retrieve(self) -> tuple[bool, Any]:
        if self.current == "corrupt":
            return False, None
        if self.current == "short":
            return True, np.zeros((H // 2, W, 3), np.uint8)
        return True, np.full((H, W, 3), (10, 20, 30), np.uint8)

    def release(self) -> None:
        self.released = True
        self._release_event.set()


def fake_camera(cap: FakeCapture, **kw: Any) -> UvcCamera:
    return UvcCamera("/dev/video0", W, H, 30.0, capture_factory=lambda dev, api: cap, **kw)


def test_corrupted_and_empty_frames_are_dropped_and_counted() -> None:
    cap = FakeCapture(["ok", "corrupt", "short", "ok"])
    cam = fake_camera(cap)
    cam.reconnect_interval_s = 60.0
    with cam:
        for _ in range(400):
            if cam.counters["frames"] == 2:
                break
            time.sleep(0.005)
        second = cam.read(max_age_s=5.0)
        assert second.seq == 3  # frames 0 and 3 delivered: the two bad slots leave a gap
        assert cam.counters["dropped"] == 2 and cam.counters["frames"] == 2
        np.testing.assert_array_equal(second.rgb[0, 0], (30, 20, 10))  # BGR from the device -> RGB
        assert second.time == pytest.approx(123.0 + 4 / 30.0)  # the buffer timestamp
    assert cap.released


def test_failing_grab_shows_as_disconnected_and_stale() -> None:
    cap = FakeCapture(["ok", "fail"])
    cam = fake_camera(cap)
    cam.reconnect_interval_s = 60.0
    with cam:
        cam.wait_frame(-1, 2.0)
        for _ in range(200):
            if cam.counters["source_failures"]:
                break
            time.sleep(0.005)
        with pytest.raises(DeviceDisconnectedError, match="grab from '/dev/video0' failed"):
            cam.read()
        assert not cam.health().ok
    assert not cam.health().connected


def test_exposure_lock_reads_back_what_the_device_took() -> None:
    cap = FakeCapture(["ok"] * 3)
    wanted = ExposureSettings(exposure_s=0.004, gain=8.0, white_balance_K=4500.0, locked=True)
    cam = fake_camera(cap, exposure=wanted)
    with cam:
        got = cam.exposure()
        assert got == ExposureSettings(exposure_s=0.004, gain=8.0, white_balance_K=4500.0, locked=True)
        assert cap.props[cv2.CAP_PROP_AUTO_EXPOSURE] == V4L2_EXPOSURE_MANUAL
        assert cap.props[cv2.CAP_PROP_AUTO_WB] == 0 and cap.props[cv2.CAP_PROP_EXPOSURE] == 40  # 100 µs units
        with pytest.raises(InvalidCommandError, match="longer than the frame period"):
            cam.lock_exposure(ExposureSettings(0.05, 1.0, 4500.0, True))
    stuck = FakeCapture(["ok"], stuck={cv2.CAP_PROP_WB_TEMPERATURE})
    with pytest.raises(DeviceError, match="white_balance_temperature did not take 4500"):
        fake_camera(stuck, exposure=wanted).connect()


def test_missing_device_and_missing_intrinsics_say_what_to_do() -> None:
    cam = UvcCamera("/dev/video-none-such", W, H, 30.0)
    with pytest.raises(DeviceDisconnectedError, match="cannot open camera '/dev/video-none-such'"):
        cam.connect()
    with pytest.raises(CalibrationError, match="pbhw calibrate intrinsics"):
        _ = cam.intrinsics
    with pytest.raises(StaleDataError):
        fake_camera(FakeCapture([])).wait_frame(-1, 0.01)
