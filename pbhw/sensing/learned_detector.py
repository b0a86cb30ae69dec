"""A learned single-object detector (torch, CPU) behind the same :class:`~pbhw.sensing.detection.Detector`
interface as the colour cues.

The network (:class:`BoxNet`) is a small fully convolutional CNN on a downscaled image: a
heat-map head whose spatial soft-argmax gives the box centre, a size head pooled with the same
weights gives log width and height, and the heat map's log-sum-exp gives an objectness logit.
Coordinates are normalised to the image, ``u_n = (u + 0.5) / W`` (pixel-centre convention,
see :mod:`pbhw.sensing.detection`), so the image size only matters through the checkpoint's record.

Checkpoints are local files read with ``torch.load(path, weights_only=True)`` (tensors and
plain values only, never a pickled object, never a download). A checkpoint records the task,
the plane and the image size it was trained for; loading it for another one is a clear
:class:`~pbhw.errors.ConfigError`, as is a missing or unreadable file.

:func:`train_box_net` fits a detector on images with ground-truth boxes (in sim: renders and
:mod:`pbhw.sim.ground_truth` boxes) within a wall-time budget.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn
from torch.nn import functional

from pbhw.errors import ConfigError, InvalidArgumentError
from pbhw.sensing.detection import PLANES, BoundingBox, Detector, FrameCheckParams

CHECKPOINT_FORMAT = "pbhw.box_net"
CHECKPOINT_VERSION = 1


@dataclass(frozen=True)
class BoxNetMeta:
    """What a checkpoint was trained for.

    Attributes:
        task: Task name ("open_cap", ...).
        plane: "far" or "near".
        image_width_px, image_height_px: Size of the camera images it accepts, in [px].
        input_width_px, input_height_px: Size the images are downscaled to for the network.
        channels: Width of the network's convolutional layers.
    """

    task: str
    plane: str
    image_width_px: int
    image_height_px: int
    input_width_px: int = 80
    input_height_px: int = 60
    channels: int = 16

    def __post_init__(self) -> None:
        if self.plane not in PLANES:
            raise ConfigError("plane", f"unknown plane {self.plane!r}; valid: {list(PLANES)}")
        for name in ("image_width_px", "image_height_px", "input_width_px", "input_height_px", "channels"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 8:
                raise ConfigError(name, f"must be an integer >= 8, got {value!r}")

    def as_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "plane": self.plane,
            "image_width_px": self.image_width_px,
            "image_height_px": self.image_height_px,
            "input_width_px": self.input_width_px,
            "input_height_px": self.input_height_px,
            "channels": self.channels,
        }


class BoxNet(nn.Module):
    """Box regressor with objectness (see the module docstring).

    ``forward(x)`` with ``x`` (N, 3, h, w) float in [0, 1] returns (N, 5): normalised centre
    (u_n, v_n) in [0, 1], log normalised size (log w_n, log h_n), objectness logit.
    """

    def __init__(self, channels: int = 16) -> None:
        super().__init__()
        c = channels
        self.backbone = nn.Sequential(
            nn.Conv2d(5, c, 3, padding=1, stride=2),  # RGB + the two pixel coordinates (CoordConv)
            nn.ReLU(),
            nn.Conv2d(c, c, 3, padding=2, dilation=2),
            nn.ReLU(),
            nn.Conv2d(c, c, 3, padding=2, dilation=2),
            nn.ReLU(),
        )
        self.heat = nn.Conv2d(c, 1, 1)
        self.size = nn.Conv2d(c, 2, 1)
        self.objectness = nn.Linear(2, 1)

    @staticmethod
    def _coords(n: int, h: int, w: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        v = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) / h
        u = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) / w
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        return uu.expand(n, 1, h, w), vv.expand(n, 1, h, w)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        uu, vv = self._coords(n, h, w, x.device)
        feats = self.backbone(torch.cat([x, uu, vv], dim=1))
        fh, fw = feats.shape[2:]
        heat = self.heat(feats).flatten(1)  # (N, fh * fw)
        weights = torch.softmax(heat, dim=1)
        gu, gv = self._coords(1, fh, fw, x.device)
        centre = torch.stack([(weights * gu.flatten(1)).sum(1), (weights * gv.flatten(1)).sum(1)], dim=1)
        size = (self.size(feats).flatten(2) * weights.unsqueeze(1)).sum(2)
        peak = torch.stack([torch.logsumexp(heat, dim=1) - math.log(heat.shape[1]), heat.max(dim=1).values], dim=1)
        return torch.cat([centre, size, self.objectness(peak)], dim=1)


def _to_input(images: Sequence[NDArray[np.uint8]] | NDArray[np.uint8], meta: BoxNetMeta) -> torch.Tensor:
    size = (meta.input_width_px, meta.input_height_px)
    small = np.stack([cv2.resize(np.ascontiguousarray(im), size, interpolation=cv2.INTER_AREA) for im in images])
    return torch.from_numpy(small).permute(0, 3, 1, 2).float().div_(255.0)


def _targets(boxes: Sequence[BoundingBox | None], meta: BoxNetMeta) -> tuple[torch.Tensor, torch.Tensor]:
    W, H = meta.image_width_px, meta.image_height_px
    rows, present = [], []
    for box in boxes:
        if box is None:
            rows.append([0.5, 0.5, 0.0, 0.0])
            present.append(0.0)
        else:
            rows.append([(box.cx_px + 0.5) / W, (box.cy_px + 0.5) / H, math.log(box.w_px / W), math.log(box.h_px / H)])
            present.append(1.0)
    return torch.tensor(rows, dtype=torch.float32), torch.tensor(present, dtype=torch.float32)


class LearnedDetector(Detector):
    """A :class:`BoxNet` as a :class:`~pbhw.sensing.detection.Detector` (torch, CPU, no grad).

    Args:
        net: The trained network (put in eval mode).
        meta: What it was trained for; images of another size are rejected (None, counted
            ``invalid_input``).
        score_threshold: Smallest objectness probability reported as a detection.
        frame_check: Whole-frame checks.
    """

    def __init__(
        self,
        net: BoxNet,
        meta: BoxNetMeta,
        score_threshold: float = 0.5,
        frame_check: FrameCheckParams | None = None,
    ) -> None:
        super().__init__(f"{meta.task}/{meta.plane}/learned", meta.plane, frame_check)
        if not 0.0 <= score_threshold <= 1.0:
            raise ConfigError("score_threshold", f"must be in [0, 1], got {score_threshold}")
        self.net = net.eval()
        self.meta = meta
        self.score_threshold = score_threshold

    def _check_input(self, rgb: Any) -> str | None:
        verdict = super()._check_input(rgb)
        if verdict is None and rgb.shape[:2] != (self.meta.image_height_px, self.meta.image_width_px):
            return "invalid_input"
        return verdict

    def predict(self, images: Sequence[NDArray[np.uint8]]) -> list[BoundingBox | None]:
        """Boxes of a batch of checked images (no input checks, no counters)."""
        if not images:
            return []
        with torch.no_grad():
            out = self.net(_to_input(images, self.meta)).numpy()
        W, H = self.meta.image_width_px, self.meta.image_height_px
        result: list[BoundingBox | None] = []
        for row in out:
            score = float(1.0 / (1.0 + math.exp(-float(row[4]))))
            if score < self.score_threshold:
                result.append(None)
                continue
            w = float(np.clip(math.exp(float(row[2])), 1.0 / W, 1.0)) * W
            h = float(np.clip(math.exp(float(row[3])), 1.0 / H, 1.0)) * H
            result.append(
                BoundingBox(cx_px=float(row[0]) * W - 0.5, cy_px=float(row[1]) * H - 0.5, w_px=w, h_px=h, score=score)
            )
        return result

    def _detect(self, rgb: NDArray[np.uint8]) -> BoundingBox | None:
        return self.predict([rgb])[0]

    # -- checkpoints ------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the checkpoint (metadata + weights, plain values and tensors only)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "meta": self.meta.as_dict(),
            "state_dict": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
        }
        torch.save(payload, path)
        return path

    @classmethod
    def load(
        cls,
        path: str | Path,
        task: str,
        plane: str,
        image_size_px: tuple[int, int],
        score_threshold: float = 0.5,
        frame_check: FrameCheckParams | None = None,
    ) -> LearnedDetector:
        """Load a local checkpoint trained for ``task``, ``plane`` and images of
        ``image_size_px`` = (width, height) in [px].

        Raises:
            ConfigError: The file is missing or unreadable, not a pbhw box-net checkpoint, of
                another version, or for another task, plane or image size.
        """
        path = Path(path)
        field = "detection.checkpoint"
        if not path.is_file():
            raise ConfigError(field, f"checkpoint file not found: {path} (train one with train_box_net)")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise ConfigError(field, f"cannot read checkpoint {path}: {exc}") from exc
        if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
            raise ConfigError(field, f"{path} is not a {CHECKPOINT_FORMAT} checkpoint")
        if payload.get("version") != CHECKPOINT_VERSION:
            raise ConfigError(field, f"{path} has version {payload.get('version')!r}, expected {CHECKPOINT_VERSION}")
        try:
            meta = BoxNetMeta(**payload["meta"])
        except (KeyError, TypeError) as exc:
            raise ConfigError(field, f"{path} has malformed metadata: {exc}") from exc
        wanted = {"task": task, "plane": plane, "image size": tuple(image_size_px)}
        found = {"task": meta.task, "plane": meta.plane, "image size": (meta.image_width_px, meta.image_height_px)}
        for key, value in wanted.items():
            if found[key] != value:
                raise ConfigError(field, f"{path} was trained for {key} {found[key]!r}, not {value!r}")
        net = BoxNet(meta.channels)
        try:
            net.load_state_dict(payload["state_dict"])
        except (KeyError, RuntimeError) as exc:
            raise ConfigError(field, f"{path} has weights that do not fit the network: {exc}") from exc
        return cls(net, meta, score_threshold, frame_check)


def _garbage(n: int, h: int, w: int, gen: torch.Generator) -> torch.Tensor:
    """``n`` network inputs (n, 3, h, w) of random pixels, half of them in 4x4 blocks."""
    out = torch.rand(n, 3, h, w, generator=gen)
    half = n // 2
    if half:
        blocks = torch.rand(half, 3, (h + 3) // 4, (w + 3) // 4, generator=gen)
        out[:half] = blocks.repeat_interleave(4, dim=2).repeat_interleave(4, dim=3)[:, :, :h, :w]
    return out


@dataclass(frozen=True)
class TrainReport:
    """What :func:`train_box_net` did: steps and epochs run, wall time in [s], final loss."""

    steps: int
    epochs: int
    wall_s: float
    final_loss: float


def train_box_net(
    images: Sequence[NDArray[np.uint8]],
    boxes: Sequence[BoundingBox | None],
    meta: BoxNetMeta,
    *,
    time_budget_s: float = 10.0,
    max_epochs: int = 10_000,
    batch_size: int = 16,
    learning_rate: float = 1e-2,
    synthetic_negatives: int = 0,
    seed: int = 0,
) -> tuple[LearnedDetector, TrainReport]:
    """Fit a :class:`BoxNet` on ``images`` (RGB (H, W, 3) uint8 of the size in ``meta``) with
    ground-truth ``boxes`` (None: object absent) by Adam, until ``time_budget_s`` [s] of wall
    time or ``max_epochs`` have passed.

    Every batch also gets ``synthetic_negatives`` images without the object (uniform or
    blocky random pixels), so that garbage input scores as no object.

    Loss: binary cross-entropy on objectness for every image; for images with a box, L1 on
    the normalised centre and on the log normalised size. Seeded (torch's global generator is
    set from ``seed``); uses the threads torch is configured with.
    """
    if len(images) != len(boxes) or not images:
        raise InvalidArgumentError(
            f"need as many boxes as images (> 0), got {len(images)} images and {len(boxes)} boxes"
        )
    expected = (meta.image_height_px, meta.image_width_px, 3)
    for i, im in enumerate(images):
        if im.dtype != np.uint8 or im.shape != expected:
            raise InvalidArgumentError(f"image {i} is {im.dtype} {im.shape}, expected uint8 {expected}")
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    x = _to_input(images, meta)
    target, present = _targets(boxes, meta)
    net = BoxNet(meta.channels)
    opt = torch.optim.Adam(net.parameters(), lr=learning_rate)
    n = len(images)
    t0 = time.perf_counter()
    steps = epochs = 0
    loss_value = math.nan
    net.train()
    while epochs < max_epochs and time.perf_counter() - t0 < time_budget_s:
        for idx in torch.randperm(n, generator=gen).split(batch_size):
            xb, tb, pb = x[idx], target[idx], present[idx]
            if synthetic_negatives > 0:
                xb = torch.cat([xb, _garbage(synthetic_negatives, xb.shape[2], xb.shape[3], gen)])
                tb = torch.cat([tb, torch.zeros(synthetic_negatives, 4)])
                pb = torch.cat([pb, torch.zeros(synthetic_negatives)])
            out = net(xb)
            mask = pb > 0.5
            loss = functional.binary_cross_entropy_with_logits(out[:, 4], pb)
            if bool(mask.any()):
                loss = loss + 10.0 * functional.l1_loss(out[mask, :2], tb[mask, :2])
                loss = loss + functional.l1_loss(out[mask, 2:4], tb[mask, 2:4])
            opt.zero_grad()
            loss.backward()
            opt.step()
            steps += 1
            loss_value = float(loss.detach())
        epochs += 1
    report = TrainReport(steps=steps, epochs=epochs, wall_s=time.perf_counter() - t0, final_loss=loss_value)
    return LearnedDetector(net, meta), report
