"""The MuJoCo world and the mocks of every device (imported as ``pbhw.sim``)."""

import os

# Offscreen rendering on a machine without a display or GPU: EGL on Mesa's software renderer.
os.environ.setdefault("MUJOCO_GL", "egl")
