"""Blending-strategy checkpoints: plain dicts of tensors, numbers and strings written with
``torch.save`` and read back with ``torch.load(..., weights_only=True)`` only, each tagged with
its strategy's format and carrying the shapes and mask it was made for; a malformed file or a
mismatch raises :class:`BlendingCheckpointError` naming both.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from pbhw.errors import PbhwError

__all__ = ["BlendingCheckpointError", "check_format", "read_checkpoint"]


class BlendingCheckpointError(PbhwError, ValueError):
    """A blending checkpoint is malformed or was made for another state size, number of
    primitives, ablation mask or strategy kind."""


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The dict saved at ``path``, loaded on the CPU with ``weights_only=True``; a missing file
    raises FileNotFoundError, an unreadable one or one that is not a dict
    :class:`BlendingCheckpointError`."""
    try:
        ckpt = torch.load(Path(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # unpickling refused or corrupt file
        raise BlendingCheckpointError(f"{path}: not a readable blending checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict):
        raise BlendingCheckpointError(f"{path}: not a blending checkpoint (a {type(ckpt).__name__})")
    return ckpt


def check_format(ckpt: dict[str, Any], expected: str, source: str) -> None:
    """:class:`BlendingCheckpointError` naming ``source`` unless ``ckpt``'s format tag is ``expected``."""
    fmt = ckpt.get("format")
    if fmt != expected:
        raise BlendingCheckpointError(f"{source}: checkpoint format {fmt!r}, expected {expected!r}")
