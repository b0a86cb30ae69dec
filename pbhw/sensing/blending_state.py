"""The blending state s_t = [b^f, b^n, f_c, p_c] the policies and the blending strategy see,
plus the object estimates g_obj^f, g_obj^n and the distance vectors d^f, d^n the primitives
use (paper section III-C).

Every entry carries its age (how long ago its sensor produced it) and a validity flag (False
when the sensor is out of range, found nothing, or its data is stale). Ablation masks (the
paper's Table III: d^f, d^r, b^f, b^r, f_c, p_c; superscript r is the near plane, n here)
select what a policy sees: a masked-out entry is zeroed with its validity flag, so the vector
keeps its layout.

Layout of :meth:`BlendingState.vector` (all in SI units / pixels):

    b^f (cx, cy, w, h) px | b^n (4) px | f_c (3) N | p_c (u, v) px | d^f (3) m | d^n (3) m |
    validity flags of those six entries (6)
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np

from pbhw.errors import ConfigError, InvalidArgumentError
from pbhw.samples import FloatArray

ENTRIES = ("b_f", "b_n", "f_c", "p_c", "d_f", "d_n")
SIZES = {"b_f": 4, "b_n": 4, "f_c": 3, "p_c": 2, "d_f": 3, "d_n": 3}
# The paper's names (Table III) for each entry; r is its near plane.
PAPER_NAMES = {"b_f": "b^f", "b_n": "b^r", "f_c": "f_c", "p_c": "p_c", "d_f": "d^f", "d_n": "d^r"}
_ALIASES = {
    **{e: e for e in ENTRIES},
    **{v.replace("^", ""): k for k, v in PAPER_NAMES.items()},
    **{v: k for k, v in PAPER_NAMES.items()},
    "bn": "b_n",
    "dn": "d_n",
}


@dataclass(frozen=True)
class AblationMask:
    """Which entries of s_t a policy sees (all by default)."""

    enabled: frozenset[str] = frozenset(ENTRIES)

    ALL: ClassVar[str] = "all"

    @classmethod
    def parse(cls, text: str) -> AblationMask:
        """``"all"``, or a comma list of entries to keep (``"b^f,f_c,p_c"``), or entries to
        drop prefixed with ``-`` (``"-p_c,-d^r"``). Names: the paper's (b^f, b^r, d^f, d^r,
        f_c, p_c) or pbhw's (b_f, b_n, d_f, d_n, f_c, p_c)."""
        text = text.strip()
        if text in ("", cls.ALL):
            return cls()
        items = [t.strip() for t in text.split(",") if t.strip()]
        drops = [t[1:] for t in items if t.startswith("-")]
        keeps = [t for t in items if not t.startswith("-")]
        if drops and keeps:
            raise ConfigError("ablation", f"{text!r}: either list entries to keep or entries to drop (-x), not both")

        def resolve(name: str) -> str:
            try:
                return _ALIASES[name]
            except KeyError:
                valid = sorted(set(PAPER_NAMES.values()) | set(ENTRIES))
                raise ConfigError("ablation", f"unknown entry {name!r}; valid: {valid}") from None

        if drops:
            return cls(frozenset(ENTRIES) - {resolve(d) for d in drops})
        return cls(frozenset(resolve(k) for k in keeps))

    def __str__(self) -> str:
        if self.enabled == frozenset(ENTRIES):
            return self.ALL
        return ",".join(PAPER_NAMES[e] for e in ENTRIES if e in self.enabled)


@dataclass(frozen=True)
class Entry:
    """One entry of the state: its value, age in [s] and validity."""

    value: FloatArray
    age_s: float
    valid: bool


def _empty(name: str) -> Entry:
    return Entry(np.zeros(SIZES[name]), float("inf"), False)


@dataclass(frozen=True)
class BlendingState:
    """s_t at one policy step.

    Attributes:
        time_s: When it was assembled, on the rig's clock.
        entries: Entry per name in ENTRIES.
        g_obj_f_m, g_obj_n_m: Tracked object position from the far / near detections, base
            frame (3,), or None when no track.
        p_ee_m: End-effector position used for d^f, d^n (3,).
        phases: The canonical states x_m (M,) of the blended primitives at this step (eq. 6),
            which a :class:`pbhw.policy.blending.BlendedPolicy` adds before asking its strategy; None
            where no blended policy assembled it.
    """

    time_s: float
    entries: dict[str, Entry] = field(default_factory=lambda: {n: _empty(n) for n in ENTRIES})
    g_obj_f_m: FloatArray | None = None
    g_obj_n_m: FloatArray | None = None
    p_ee_m: FloatArray | None = None
    phases: FloatArray | None = None

    def __getitem__(self, name: str) -> Entry:
        return self.entries[name]

    @staticmethod
    def size() -> int:
        return sum(SIZES.values()) + len(ENTRIES)

    @staticmethod
    def vector_slice(name: str) -> tuple[slice, int]:
        """Where entry ``name`` lies in :meth:`vector`: its values' slice and its flag's index."""
        start = sum(SIZES[e] for e in ENTRIES[: ENTRIES.index(name)])
        return slice(start, start + SIZES[name]), sum(SIZES.values()) + ENTRIES.index(name)

    def vector(self, mask: AblationMask | None = None) -> FloatArray:
        """The flat state (see the module docstring), masked entries and invalid ones zeroed."""
        mask = mask or AblationMask()
        parts, flags = [], []
        for name in ENTRIES:
            entry = self.entries[name]
            on = name in mask.enabled and entry.valid
            parts.append(entry.value if on else np.zeros(SIZES[name]))
            flags.append(1.0 if on else 0.0)
        return np.concatenate([*parts, np.array(flags)])


TARGETS = ("d_f", "d_n")
"""The distance entries d = g − y to a sensed target."""


class TargetHold:
    """s_t with each lost target held where it was last seen, as the skills see it.

    A DMP holds a lost d^f / d^n as the sensed target's position in the base frame
    (:class:`pbhw.policy.feature_hold.FeatureHold`: the objects are static, the arm's position is known), so
    its reach keeps driving to a knob whose centre has left the finger camera's view. A state
    strategy that saw the loss itself would learn *when* each object's far part leaves the
    view (on the cap, only after reach; on the dial, during reach), not the hand-over. Through
    this hold it sees d = g_last − y, valid, with the age of the sighting; boxes, forces and
    contact pixels pass as they are. :meth:`reset` at every episode start."""

    def __init__(self) -> None:
        self._seen: dict[str, tuple[FloatArray, float]] = {}  # entry -> (g [m], when it was sensed [s])

    def reset(self) -> None:
        self._seen.clear()

    def __call__(self, state: BlendingState) -> BlendingState:
        p = state.p_ee_m
        if p is None:
            return state
        entries = dict(state.entries)
        for name in TARGETS:
            entry = entries[name]
            if entry.valid:
                self._seen[name] = (p + entry.value, state.time_s - entry.age_s)
            elif name in self._seen:
                g, sensed_s = self._seen[name]
                entries[name] = Entry(g - p, state.time_s - sensed_s, True)
        return replace(state, entries=entries)


class ClosingSpeed:
    """How fast a distance shrank over the last ``window_s`` [m/s]: (d then − d now) / elapsed,
    from the oldest reading still inside the window (a reading one window back is kept, within a
    1 µs tolerance). ``None`` while the distance is not seen or the window has not half filled.
    :meth:`reset` forgets the readings."""

    def __init__(self, window_s: float) -> None:
        self.window_s = float(window_s)
        self._history: list[tuple[float, float]] = []

    def reset(self) -> None:
        self._history = []

    def __call__(self, t_s: float, d_m: float | None) -> float | None:
        if d_m is not None:
            self._history.append((t_s, d_m))
        self._history = [(t, d) for t, d in self._history if t_s - t <= self.window_s + 1e-6]
        if d_m is None or t_s - self._history[0][0] < 0.5 * self.window_s:
            return None
        t0, d0 = self._history[0]
        return (d0 - d_m) / (t_s - t0)


CLOSING_UNKNOWN_M_S = 1.0
"""The closing-speed entry of :class:`BlendObservation` while it is unknown: closing fast (no
hand-over waits on a settled d^n that is not seen)."""


class BlendObservation:
    """What the state-dependent strategy's network takes: s_t under an ablation mask
    (:meth:`BlendingState.vector`), each lost target held (:class:`TargetHold`) where asked, and
    with ``n_phases`` > 0 the blended primitives' canonical states x_m appended
    (:attr:`BlendingState.phases`).

    The phases are the blended system's own state: eq. 6 advances a primitive's x only while
    the blend holds it, so x says how far each skill has run. Without them the network sees
    only the sensors and must tell from the object alone which skill is due, which ties it to
    the object it was trained on.

    With ``closing_window_s`` > 0 one more entry follows: how fast the sensed |d^n| shrank over
    the last ``closing_window_s`` [m/s] (raw d^n, not held; clipped to ±1), or
    :data:`CLOSING_UNKNOWN_M_S` while d^n is not seen or the window has not half filled. It is
    what the hand-over rule reads to end adjust (:class:`pbhw.policy.handover_rule.HandoverRule`) and
    s_t alone does not carry. One instance per strategy or environment; :meth:`reset` at every
    episode start."""

    def __init__(
        self, mask: AblationMask | None = None, hold_targets: bool = False, n_phases: int = 0,
        closing_window_s: float = 0.0,
    ) -> None:  # fmt: skip
        if n_phases < 0:
            raise ConfigError("blend-state.phases", f"n_phases must be >= 0, got {n_phases}")
        if not 0.0 <= closing_window_s <= 1.0:
            raise ConfigError("blend-state.closing_window_s", f"must be in [0, 1] s, got {closing_window_s}")
        self.mask = mask or AblationMask()
        self.hold = TargetHold() if hold_targets else None
        self.n_phases = int(n_phases)
        self.closing_window_s = float(closing_window_s)
        self._closing = ClosingSpeed(self.closing_window_s)

    def size(self) -> int:
        """D, the length of the observation."""
        return BlendingState.size() + self.n_phases + (1 if self.closing_window_s > 0 else 0)

    def reset(self) -> None:
        if self.hold is not None:
            self.hold.reset()
        self._closing.reset()

    def _closing_m_s(self, state: BlendingState) -> float:
        dn = state["d_n"]
        # Asked every step (evaluation) or every decision (training): the window keeps the
        # reading one decision back.
        v = self._closing(state.time_s, float(np.linalg.norm(dn.value)) if dn.valid else None)
        return CLOSING_UNKNOWN_M_S if v is None else float(np.clip(v, -1.0, 1.0))

    def __call__(self, state: BlendingState) -> FloatArray:
        vec = (state if self.hold is None else self.hold(state)).vector(self.mask)
        parts = [vec]
        if self.n_phases:
            if state.phases is None or len(state.phases) != self.n_phases:
                got = None if state.phases is None else len(state.phases)
                raise InvalidArgumentError(
                    f"the observation takes {self.n_phases} primitive phases, the state has {got}"
                )
            parts.append(np.asarray(state.phases, dtype=np.float64))
        if self.closing_window_s > 0:
            parts.append(np.array([self._closing_m_s(state)]))
        return parts[0] if len(parts) == 1 else np.concatenate(parts)
