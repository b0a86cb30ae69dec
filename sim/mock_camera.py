"""MuJoCo-rendered mocks of the finger camera (RGB) and the fixed camera (RGB-D).

Frames, intrinsics and poses are those of :mod:`pbhw.sim.camera_geometry` (OpenCV optical
frames in the robot base frame "O"); images come from :mod:`pbhw.sim.camera_renderer`.

Frame k is due at ``t_connect + k / rate_Hz`` of simulation time (jittered with
``frame_jitter_frac``) and captured at the first control tick at or after it; ``time`` is that
tick (mid-exposure), ``host_time`` when it was delivered. The finger LED's near-field light is a
photometric model on a depth render (``led_gain_counts``, e-folding ``led_falloff_m``, nothing
beyond ``led_range_m``; :mod:`pbhw.sim.finger_led_light`), weighted by the fraction of the
exposure the LED was lit. Faults: ``drop``, ``late``, ``freeze``, ``disconnect``. One offscreen
renderer per camera, one render pass per frame, rendered when the frame is first read; Gaussian
pixel noise from a shared bank at offsets drawn from the device's own stream
(:mod:`pbhw.sim.image_noise`).

The model in full (frames, timing, the LED's light, faults, rendering): docs/sim.md.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import ClassVar

import mujoco
import numpy as np
from numpy.typing import NDArray

from pbhw.errors import (
    DeviceDisconnectedError,
    DeviceError,
    InvalidArgumentError,
    InvalidCommandError,
    StaleDataError,
)
from pbhw.franka_constants import FINGER_LED
from pbhw.interfaces import ExposureSettings, RgbCamera, RgbdCamera, requires_connection
from pbhw.rig_config import CameraConfig
from pbhw.samples import CameraIntrinsics, FloatArray, Health, ImageSample, RgbdSample
from pbhw.sim.camera_geometry import SceneState, T_world_optical, camera_id, camera_intrinsics, skin_plane_z_m
from pbhw.sim.camera_renderer import CameraRenderer
from pbhw.sim.faults import DelayLine, FaultInjector, device_rng
from pbhw.sim.finger_led_light import LED_GREEN_BLUE_FRACTION, LedGlow
from pbhw.sim.image_noise import PixelNoise, expose_frame
from pbhw.sim.mock_board import led_on_fraction
from pbhw.sim.world import SimWorld

CAMERA_FAULT_KINDS = ("drop", "late", "freeze", "disconnect")
"""Fault kinds a camera accepts."""

DEFAULT_WHITE_BALANCE_K = 6500.0
_LED_LOG_LEN = 4096  # frames whose LED exposure fraction is kept for queries
_TIME_EPS_S = 1e-9


@dataclasses.dataclass
class _Frame:
    """One captured frame: the scene at its tick and its draws (LED light, noise offset); the
    pixels are rendered when the frame is first read (:meth:`MockRgbCamera._pixels`)."""

    time_s: float
    seq: int
    scene: SceneState
    led_counts: float
    noise_offset: int
    exposure_s: float
    host_time_s: float = math.nan
    rgb: NDArray[np.uint8] | None = None
    depth_m: NDArray[np.float32] | None = None


class MockRgbCamera(RgbCamera):
    """A MuJoCo-rendered RGB camera (the finger camera), in lockstep with the world.

    Args:
        world: The simulated world.
        config: Image size, frame rate, exposure, pixel noise.
        camera: MJCF camera name (``"finger_cam"`` or ``"fixed_cam"``).
        name: Device name: names the random stream and selects the faults addressed to it
            (``"finger_camera"`` / ``"fixed_camera"``).

    ``counters`` (also in :meth:`health`): ``frames`` delivered, ``dropped``, ``late``,
    ``frozen`` (slots that produced no new frame while frozen), ``disconnected`` (slots lost
    while the link was down), ``stale_reads``.
    """

    _with_depth: ClassVar[bool] = False

    def __init__(self, world: SimWorld, config: CameraConfig, camera: str, name: str) -> None:
        super().__init__(name)
        self._world = world
        self._config = config
        self._camera = camera
        self._intrinsics = camera_intrinsics(world.model, camera, config.width_px, config.height_px)
        self._period_s = 1.0 / config.rate_Hz
        self._rng = device_rng(world, name)
        fault_rng, jitter_rng = self._rng.spawn(2)
        self._faults = FaultInjector(world.config.faults, name, fault_rng, allowed_kinds=CAMERA_FAULT_KINDS)
        self._jitter_rng = jitter_rng
        self._noise = PixelNoise(self._rng, config.width_px * config.height_px * 3, config.noise_std)
        self._next_due_s = 0.0  # with frame jitter: the due time of the next frame
        self._skin_z_m = skin_plane_z_m(world.model, camera)
        on_arm = int(world.model.cam_bodyid[camera_id(world.model, camera)]) in world.arm_body_ids
        has_led = int(mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_LIGHT, FINGER_LED)) >= 0
        self._models_led = on_arm and has_led and self._skin_z_m is not None
        self._led_log: collections.OrderedDict[int, float] = collections.OrderedDict()
        self._exposure = ExposureSettings(
            exposure_s=config.exposure_s, gain=1.0, white_balance_K=DEFAULT_WHITE_BALANCE_K, locked=False
        )
        self._renderer: CameraRenderer | None = None
        self._hook_registered = False
        self._pending: DelayLine[_Frame] = DelayLine()
        self._latest_frame: _Frame | None = None
        self._latest_image: ImageSample | None = None
        self._latest_rgbd: RgbdSample | None = None
        self._t_connect_s = 0.0
        self._slot = 0  # index of the next due frame since connect
        self._seq = 0
        self.counters: dict[str, int] = dict.fromkeys(
            ("frames", "dropped", "late", "frozen", "disconnected", "stale_reads"), 0
        )

    # -- lifecycle --------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._renderer is not None

    def connect(self) -> None:
        """Create the renderer and start capturing on the world's ticks (no-op if open)."""
        if self._renderer is not None:
            return
        self._renderer = CameraRenderer(self._world, self._camera, self._config.width_px, self._config.height_px)
        self._pending.clear()
        self._latest_frame = self._latest_image = self._latest_rgbd = None
        self._t_connect_s = self._world.clock.now()
        self._next_due_s = self._t_connect_s
        self._slot = 0
        self._seq = 0
        self._led_log.clear()
        self._world.add_tick_hook(self._on_tick)
        self._hook_registered = True

    def close(self) -> None:
        """Stop capturing and free the renderer. Idempotent."""
        if self._hook_registered:
            self._world.remove_tick_hook(self._on_tick)
            self._hook_registered = False
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._pending.clear()

    def health(self) -> Health:
        counters = dict(self.counters)
        if self._renderer is None:
            return Health(connected=False, ok=False, detail="closed", counters=counters)
        now = self._world.clock.now()
        if self._faults.disconnected(now):
            return Health(connected=False, ok=False, detail="link down (injected disconnect)", counters=counters)
        if self._latest_frame is None:
            return Health(connected=True, ok=True, detail="waiting for the first frame", counters=counters)
        age_s = now - self._latest_frame.time_s
        if age_s > self._default_max_age_s:
            return Health(
                connected=True, ok=False, detail=f"newest frame is {age_s * 1e3:.1f} ms old", counters=counters
            )
        return Health(connected=True, ok=True, detail="streaming", counters=counters)

    # -- properties -------------------------------------------------------------------------
    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    @property
    def frame_period_s(self) -> float:
        return self._period_s

    @property
    def camera(self) -> str:
        """The MJCF camera name."""
        return self._camera

    @property
    def _default_max_age_s(self) -> float:
        return 3.0 * self._period_s

    def T_world_optical(self) -> FloatArray:
        """Pose (4, 4) of this camera's optical frame in the world frame now (see camera_geometry)."""
        return T_world_optical(self._world, self._camera)

    @property
    def models_led(self) -> bool:
        """Whether frames carry the finger LED's near-field light (arm camera, LED in scene)."""
        return self._models_led

    def led_on_fraction(self, seq: int) -> float | None:
        """Ground truth: the fraction in [0, 1] of frame ``seq``'s exposure during which the
        finger LED was lit (0 for a camera without the LED model), or None if that frame was
        not captured in this session or is no longer remembered (the last 4096 are)."""
        return self._led_log.get(seq)

    # -- frames -----------------------------------------------------------------------------
    @requires_connection
    def latest(self) -> ImageSample | None:
        """The newest delivered frame, or None; raises DeviceDisconnectedError while the link
        is down."""
        self._check_link()
        return self._image()

    @requires_connection
    def read(self, max_age_s: float | None = None) -> ImageSample:
        """The newest frame; StaleDataError if it is older than ``max_age_s`` [s] (default
        three frame periods) on the sim clock, or if there is none yet."""
        self._check_fresh(max_age_s)
        image = self._image()
        assert image is not None
        return image

    @requires_connection
    def exposure(self) -> ExposureSettings:
        return self._exposure

    @requires_connection
    def lock_exposure(self, settings: ExposureSettings) -> None:
        """Fix exposure, gain and white balance; recorded in every following frame."""
        values = {
            "exposure_s": settings.exposure_s,
            "gain": settings.gain,
            "white_balance_K": settings.white_balance_K,
        }
        for key, value in values.items():
            if not math.isfinite(value) or value <= 0.0:
                raise InvalidCommandError(f"{self.name}: {key} must be finite and > 0, got {value}")
        if settings.exposure_s > self._period_s:
            raise InvalidCommandError(
                f"{self.name}: exposure_s {settings.exposure_s} s exceeds the frame period {self._period_s:.6f} s"
            )
        self._exposure = dataclasses.replace(settings, locked=True)

    def _check_link(self) -> None:
        if self._faults.disconnected(self._world.clock.now()):
            raise DeviceDisconnectedError(f"{self.name}: camera link is down")

    def _check_fresh(self, max_age_s: float | None) -> None:
        limit_s = self._default_max_age_s if max_age_s is None else max_age_s
        if not limit_s > 0.0:
            raise InvalidArgumentError(f"max_age_s must be > 0, got {max_age_s}")
        self._check_link()
        frame = self._latest_frame
        age_s = math.inf if frame is None else self._world.clock.now() - frame.time_s
        if age_s > limit_s:
            self.counters["stale_reads"] += 1
            raise StaleDataError(self.name, age_s, limit_s)

    # -- capture ----------------------------------------------------------------------------
    def _on_tick(self) -> None:
        now = self._world.clock.now()
        for frame in self._pending.pop_due(now):
            self._publish(frame, now)
        if self._config.frame_jitter_frac > 0.0:
            if now + _TIME_EPS_S < self._next_due_s:
                return
            frac = self._config.frame_jitter_frac
            while self._next_due_s <= now + _TIME_EPS_S:  # skipped slots are uncounted
                self._next_due_s += self._period_s * (1.0 + self._jitter_rng.uniform(-frac, frac))
        else:
            if now + _TIME_EPS_S < self._t_connect_s + self._slot * self._period_s:
                return
            # Next due slot strictly after now (a long gap between hooks skips slots, uncounted).
            self._slot = math.floor((now + _TIME_EPS_S - self._t_connect_s) / self._period_s) + 1
        seq = self._seq
        self._seq += 1
        if self._faults.disconnected(now):
            self.counters["disconnected"] += 1
            return
        if self._faults.frozen(now):
            self.counters["frozen"] += 1
            return
        if self._faults.drops(now):
            self.counters["dropped"] += 1
            return
        frame = self._capture(now, seq)
        delay_s = self._faults.delay_s(now)
        if delay_s > 0.0:
            self.counters["late"] += 1
            self._pending.push(frame, now + delay_s)
        else:
            self._publish(frame, now)

    def _capture(self, now_s: float, seq: int) -> _Frame:
        """The frame of this tick: the scene state and this frame's draws (LED light from the
        board's schedule, the noise window), taken now; nothing is rendered yet."""
        renderer = self._renderer
        assert renderer is not None
        led_counts = self._led_counts(now_s, seq)
        return _Frame(
            time_s=now_s,
            seq=seq,
            scene=renderer.capture_scene(self._world.data),
            led_counts=led_counts,
            noise_offset=self._noise.next_offset(),
            exposure_s=self._exposure.exposure_s,
        )

    def _pixels(self, frame: _Frame) -> _Frame:
        """Render ``frame`` if it is not yet: the very image an eager render at its tick gives
        (the scene, lights, LED light and noise window all as captured then)."""
        if frame.rgb is not None:
            return frame
        renderer = self._renderer
        if renderer is None:
            raise DeviceError(f"{self.name}: the camera is closed")
        renderer.update_state(frame.scene)
        # One pass; its depth buffer too when the frame has depth or the LED's light needs it.
        rendered, depth = renderer.render(depth=self._with_depth or frame.led_counts > 0.0)
        glow = None
        if frame.led_counts > 0.0 and self._skin_z_m is not None and depth is not None:
            c = self._config
            glow = LedGlow(depth, self._skin_z_m, frame.led_counts, c.led_falloff_m, c.led_range_m)
        rgb = self._add_noise(rendered, frame.noise_offset, glow)
        rgb.flags.writeable = False
        if depth is not None and self._with_depth:
            depth.flags.writeable = False
            frame.depth_m = depth
        frame.rgb = rgb
        return frame

    def _led_counts(self, now_s: float, seq: int) -> float:
        """The LED's light at the skin in [8-bit counts] for a frame captured at ``now_s``:
        ``led_gain_counts`` scaled by the fraction of the exposure the LED was lit (logged
        per frame), 0 for a camera without the LED model."""
        if not self._models_led:
            return 0.0
        half_s = 0.5 * self._exposure.exposure_s
        fraction = led_on_fraction(self._world, now_s - half_s, now_s + half_s)
        self._led_log[seq] = fraction
        while len(self._led_log) > _LED_LOG_LEN:
            self._led_log.popitem(last=False)
        return max(0.0, fraction * self._config.led_gain_counts)

    def _add_noise(
        self, rgb: NDArray[np.uint8], noise_offset: int, glow: LedGlow | None = None
    ) -> NDArray[np.uint8]:
        """Add the LED light (red, and a little green and blue) and pixel noise; round to uint8."""
        if self._noise.noise_std <= 0.0 and glow is None and self._config.image_gain == 1.0:
            return rgb
        return expose_frame(
            rgb, self._noise, gain=self._config.image_gain, glow=glow, green_blue_fraction=LED_GREEN_BLUE_FRACTION,
            offset=noise_offset,
        )  # fmt: skip

    def _publish(self, frame: _Frame, host_time_s: float) -> None:
        if self._latest_frame is not None and frame.seq <= self._latest_frame.seq:
            return  # an older frame overtaken by a newer one: keep the newest
        frame.host_time_s = host_time_s
        self._latest_frame = frame
        self._latest_image = self._latest_rgbd = None  # built when first read
        self.counters["frames"] += 1

    def _image(self) -> ImageSample | None:
        """The newest delivered frame as an ImageSample (rendered on first use)."""
        frame = self._latest_frame
        if frame is None:
            return None
        if self._latest_image is None or self._latest_image.seq != frame.seq:
            self._pixels(frame)
            assert frame.rgb is not None
            self._latest_image = ImageSample(
                time=frame.time_s, host_time=frame.host_time_s, seq=frame.seq, rgb=frame.rgb,
                exposure_s=frame.exposure_s,
            )  # fmt: skip
        return self._latest_image

    def _rgbd(self) -> RgbdSample | None:
        """The newest delivered frame with its depth (rendered on first use)."""
        frame = self._latest_frame
        if frame is None:
            return None
        if self._latest_rgbd is None or self._latest_rgbd.seq != frame.seq:
            self._pixels(frame)
            assert frame.rgb is not None and frame.depth_m is not None
            self._latest_rgbd = RgbdSample(
                time=frame.time_s, host_time=frame.host_time_s, seq=frame.seq, rgb=frame.rgb, depth_m=frame.depth_m,
                exposure_s=frame.exposure_s,
            )  # fmt: skip
        return self._latest_rgbd


class MockRgbdCamera(MockRgbCamera, RgbdCamera):
    """A MuJoCo-rendered RGB-D camera (the fixed Azure-Kinect-like camera).

    Same arguments as :class:`MockRgbCamera`; every frame also carries depth along the optical
    axis in [m], registered to the colour image (same camera), 0 where nothing was hit.
    """

    _with_depth: ClassVar[bool] = True

    @requires_connection
    def latest_rgbd(self) -> RgbdSample | None:
        self._check_link()
        return self._rgbd()

    @requires_connection
    def read_rgbd(self, max_age_s: float | None = None) -> RgbdSample:
        self._check_fresh(max_age_s)
        rgbd = self._rgbd()
        assert rgbd is not None
        return rgbd
