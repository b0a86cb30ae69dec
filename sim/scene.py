"""Compose the task scenes from the MJCF assets, and export them as standalone files.

A scene is ``scene_base.xml`` (table, lights, fixed camera) + ``panda_finger.xml`` (the arm,
attached at the world origin with its own names) + one task object (attached at the
``object_mount`` frame).
"""

from __future__ import annotations

import contextlib
import contextvars
import shutil
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import mujoco

from pbhw.errors import ConfigError
from pbhw.franka_constants import arm_model_path
from pbhw.tasks import TASKS


@dataclass(frozen=True)
class TaskObject:
    """What a task scene adds: the object file, its reward joint, and the success rule.

    Attributes:
        asset: File name under ``sim/assets/objects``.
        joint: The object joint the reward sensor measures.
        target_site: Site the far-plane detector should find (object centre).
        contact_site: Site where the finger acts on the object.
        success_angle_rad: Joint angle beyond which the task counts as done.
        reset_angle_rad: The object's reset state (cap closed, dial at zero, breaker off).
    """

    asset: str
    joint: str
    target_site: str
    contact_site: str
    success_angle_rad: float
    reset_angle_rad: float = 0.0


TASK_OBJECTS: dict[str, TaskObject] = {
    "open_cap": TaskObject("ketchup_bottle.xml", "cap_hinge", "target_far", "cap_tab_site", 1.5708),
    "turn_dial": TaskObject("dial.xml", "dial_joint", "target_far", "dial_fin_press", 1.0472),
    # The breaker is on once its rocker is past centre; success needs it latched at the on stop.
    "turn_breaker": TaskObject("breaker.xml", "breaker_lever", "target_far", "breaker_front", 0.2, -0.2618),
}


SceneExtra = Callable[[mujoco.MjSpec], None]
"""Something added to a composed scene spec before it is compiled (e.g. the calibration board
of :mod:`pbhw.sim.charuco_target`)."""

_CONTEXT_EXTRAS: contextvars.ContextVar[tuple[SceneExtra, ...]] = contextvars.ContextVar(
    "pbhw_scene_extras", default=()
)


@contextlib.contextmanager
def scene_extras(*extras: SceneExtra) -> Iterator[None]:
    """Scenes built inside this block (e.g. by ``open_rig("sim", ...)``) get ``extras`` too,
    after any passed to :func:`build_scene_spec` explicitly (the calibration procedures use it
    to put a board into the rig's scene without a rig option for it)."""
    token = _CONTEXT_EXTRAS.set(_CONTEXT_EXTRAS.get() + tuple(extras))
    try:
        yield
    finally:
        _CONTEXT_EXTRAS.reset(token)


def assets_dir() -> Path:
    """Folder of the MJCF assets."""
    return Path(str(resources.files("pbhw.sim") / "assets"))


def arm_xml_path() -> Path:
    """The arm model: the one file both MuJoCo and Pinocchio load
    (:func:`pbhw.franka_constants.arm_model_path`)."""
    return arm_model_path()


def task_object(task: str) -> TaskObject:
    """The object of ``task``; a clear error for an unknown task."""
    try:
        return TASK_OBJECTS[task]
    except KeyError:
        raise ConfigError("task", f"unknown task {task!r}; valid tasks: {list(TASKS)}") from None


@contextlib.contextmanager
def _quiet_empty_prefix() -> Iterator[None]:
    """Silence MuJoCo's warning about attaching with an empty prefix (our asset names are
    unique, so no prefix is needed); every other MuJoCo warning still goes through."""
    previous = mujoco.get_mju_user_warning()

    def forward(message: str) -> None:
        if "empty prefix" in message:
            return
        if previous is not None:
            previous(message)
        else:
            warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)

    mujoco.set_mju_user_warning(forward)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*empty prefix.*", category=UserWarning)
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def build_scene_spec(task: str, extras: Sequence[SceneExtra] = ()) -> mujoco.MjSpec:
    """The composed (uncompiled) scene of ``task``, with each of ``extras`` (then those of an
    enclosing :func:`scene_extras` block) applied in order."""
    obj = task_object(task)
    root = assets_dir()
    scene = mujoco.MjSpec.from_file(str(root / "scene_base.xml"))
    arm = mujoco.MjSpec.from_file(str(root / "panda_finger.xml"))
    item = mujoco.MjSpec.from_file(str(root / "objects" / obj.asset))
    mounts = [f for f in scene.frames if f.name == "object_mount"]
    with _quiet_empty_prefix():
        scene.attach(arm, frame=scene.worldbody.add_frame(), prefix="")
        scene.attach(item, frame=mounts[0], prefix="")
    scene.modelname = f"pbhw_{task}"
    for extra in (*extras, *_CONTEXT_EXTRAS.get()):
        extra(scene)
    return scene


def build_scene(task: str, extras: Sequence[SceneExtra] = ()) -> mujoco.MjModel:
    """The compiled scene of ``task`` (with ``extras``, see :func:`build_scene_spec`)."""
    spec = build_scene_spec(task, extras)
    with _quiet_empty_prefix():
        return spec.compile()


def export_scene(task: str, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``scene.xml`` (the composed task scene) and ``arm.xml`` (the arm alone).

    ``scene.xml`` is ``scene_base.xml`` that attaches (MJCF ``<attach>``) ``arm.xml`` and the
    task object's file, both copied beside it, so the arm MuJoCo simulates is byte for byte the
    file Pinocchio loads (``MjSpec.to_xml`` would round every number to 6 significant digits,
    and reorders the bodies, scrambling the keyframe). Both load with plain MuJoCo.
    Returns (scene path, arm path).
    """
    obj = task_object(task)  # ConfigError for an unknown task, before anything is written
    root = assets_dir()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arm_path = out / "arm.xml"
    shutil.copyfile(arm_xml_path(), arm_path)
    object_src = root / "objects" / obj.asset
    shutil.copyfile(object_src, out / obj.asset)
    object_body = mujoco.MjSpec.from_file(str(object_src)).worldbody.first_body().name

    xml = ET.parse(root / "scene_base.xml").getroot()
    xml.set("model", f"pbhw_{task}")
    asset = xml.find("asset")
    if asset is None:
        asset = ET.SubElement(xml, "asset")
    ET.SubElement(asset, "model", name="arm", file=arm_path.name)
    ET.SubElement(asset, "model", name="object", file=obj.asset)
    world = xml.find("worldbody")
    assert world is not None
    # Same order as build_scene_spec: the arm first, then the object at its mount.
    ET.SubElement(world, "attach", model="arm", body="link0", prefix="")
    mount = world.find("frame[@name='object_mount']")
    assert mount is not None, "scene_base.xml lost its object_mount frame"
    world.remove(mount)
    world.append(mount)
    ET.SubElement(mount, "attach", model="object", body=object_body, prefix="")
    scene_path = out / "scene.xml"
    ET.indent(xml)
    scene_path.write_text(ET.tostring(xml, encoding="unicode") + "\n")
    with _quiet_empty_prefix():
        mujoco.MjModel.from_xml_path(str(scene_path))
        mujoco.MjModel.from_xml_path(str(arm_path))
    return scene_path, arm_path
