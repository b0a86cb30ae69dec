"""The tuned training presets, as data: which searches a transfer runs and with what settings.

The measured runs behind each value: docs/experiments.md, section "Training the shipped
policies: what was tried".
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from pbhw.learning.skill_refinement import RefineConfig

TRANSFER_REFINE: dict[str, RefineConfig] = {
    "turn_breaker": RefineConfig(iterations=16, samples=8),
    "turn_dial": RefineConfig(iterations=16, samples=8),
}
"""The default refinement of a transferred task's final skill, per task (regression only where
there is no entry); why 16 x 8: docs/experiments.md, "In-chain refinement of the transfers"."""


REFINED_IN_CHAIN: dict[str, dict[str, Any]] = {
    "blend-time": {"keep": "best", "iterations": 12, "samples": 16, "epsilon": 0.3},
    "blend-state": {"keep": "best"},
}
"""Transfers whose final skill is REPS-refined again in their own chain: the task's
:data:`TRANSFER_REFINE` entry with the fields named here replaced (:class:`RefineConfig`). The
skill set's final skill was refined in baseline 1's chain, and each blend hands over at its own
height and time; the press is learnt for the chain it is refined in, so the unrefined skill fails
in a blend's chain. ``keep="best"`` because the press term can lead the search past where presses
start to fail; the time blend's search takes smaller steps over larger batches because its final
skills start above the object."""


def in_chain_refine(method: str, task: str) -> RefineConfig | None:
    """The :class:`RefineConfig` of ``method``'s transfer to ``task`` (:data:`REFINED_IN_CHAIN`),
    or None where its final skill is not refined in its chain."""
    cfg = TRANSFER_REFINE.get(task)
    if method not in REFINED_IN_CHAIN or cfg is None:
        return None
    return replace(cfg, **REFINED_IN_CHAIN[method])


__all__ = ["REFINED_IN_CHAIN", "TRANSFER_REFINE", "in_chain_refine"]
