"""The state blend's imitation of its teacher
(:func:`pbhw.learning.state_blend_training.train_state_blending`): the cross-entropy fit of the
actor's blend to the teacher's ratios (:class:`Imitation`, also the behaviour-cloning anchor
after every SAC update), its data — the teacher's states and copies of them with the object's
geometry varied plane by plane (:func:`geometry_augmented`), so that what the network learns on
the cap is the hand-overs, not the cap's shape — and the warm start before SAC
(:func:`warm_start`: input normalisation, the fit, the critics' warm-up). How and why:
docs/training.md and docs/experiments.md.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray

from pbhw.learning.sac import SAC
from pbhw.samples import FloatArray
from pbhw.sensing.blending_state import BlendingState

if TYPE_CHECKING:
    from pbhw.learning.state_blend_training import StateBlendConfig


class Imitation:
    """Cross-entropy of the actor's deterministic blend to the teacher's ratios on the teacher's
    states (its own Adam over the trunk and the mean head, batches of 256, seeded)."""

    def __init__(self, agent: SAC, states: FloatArray, ratios: FloatArray, lr: float, seed: int) -> None:
        self.actor = agent.actor
        self.obs = torch.as_tensor(states, dtype=torch.float32)
        self.target = torch.as_tensor(ratios, dtype=torch.float32)
        self.gen = torch.Generator().manual_seed(seed)
        self.opt = torch.optim.Adam([*self.actor.trunk.parameters(), *self.actor.mean.parameters()], lr=lr)

    def step(self) -> None:
        """One Adam step on a seeded batch of the teacher's states (256, or all if fewer)."""
        idx = torch.randint(0, len(self.obs), (min(256, len(self.obs)),), generator=self.gen)
        logits = self.actor.logit_scale * self.actor.deterministic(self.obs[idx])
        loss = -(self.target[idx] * torch.log_softmax(logits, dim=-1)).sum(-1).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()

    def distance(self) -> float:
        """Mean total-variation distance between the actor's blend and the teacher's."""
        with torch.no_grad():
            return float(0.5 * (self.actor.blend(self.obs) - self.target).abs().sum(-1).mean())


def geometry_augmented(
    states: FloatArray, ratios: FloatArray, cfg: StateBlendConfig, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """The teacher's (states, ratios) and ``cfg.geometry_copies`` copies of them as if the
    object were shaped otherwise, each copy with its own draw:

    * where the teacher ran reach (primitive 0), the *near*-plane entries move: d^n by an offset
      (uniform within ``geometry_offset_m`` per axis), b^n's centre by up to
      ``geometry_box_px`` and its size by a factor in [0.5, 1.5];
    * everywhere else the *far*-plane entries move the same way (d^f, b^f), or, in half the
      copies, are lost (invalid, as when the far part leaves the finger camera's view), and
      b^n's size is scaled (b^n's centre and d^n, which end adjust, stay exact);
    * with ``cfg.hold_targets`` (d^f held once seen, :class:`pbhw.sensing.blending_state.TargetHold`),
      in half the copies b^f is also lost where the teacher ran reach: the far part may leave
      the view during reach (the dial's knob does), and only its held d^f then goes on;
    * with ``cfg.farther_offset_m``, where the teacher ran adjust, d^n moves farther from where
      adjust handed over (see :class:`StateBlendConfig`);
    * with ``cfg.vary_unread``, what the hand-over rule does not read changes: where the
      teacher ran the final skill, f_c turns by a random rotation, scales by a factor in
      [1/3, 3] and gains noise of up to 8 N per axis and row; past reach, reach's phase (frozen
      there) drops to a draw in [0.4, 1] where it was higher.

    Columns past the validity flags (the primitives' phases, :attr:`StateBlendConfig.phases`)
    stay exact. The entries that decide a hand-over (d^f ends reach, d^n ends adjust, f_c / p_c end
    contact) so stay exact, but the network cannot key on what one object has and another has
    not: the fixed offset between its far and near parts, the size of its near part, the moment
    its far part leaves the view (the causes of a transferred state blend that never left
    reach, or never left adjust). Invalid (zeroed) entries stay zero."""
    out_s, out_r = [states], [ratios]
    running = np.argmax(ratios, axis=1)
    reach = running == 0
    adjust = running == 1
    final = running == ratios.shape[1] - 1
    handover_n = _adjust_handover_d_n(states, running)
    for _ in range(cfg.geometry_copies):
        s = states.copy()
        _move_plane(s, reach, "b_n", "d_n", cfg, rng)
        if cfg.hold_targets and rng.random() < 0.5:
            _lose(s, reach, ("b_f",))
        if rng.random() < 0.5:
            _move_plane(s, ~reach, "b_f", "d_f", cfg, rng)
        else:
            _lose(s, ~reach, ("b_f", "d_f"))
        _move_plane(s, ~reach, "b_n", None, cfg, rng)
        _push_farther(s, adjust, handover_n, cfg.farther_offset_m, rng)
        if cfg.vary_unread:
            _vary_unread(s, final, reach, rng)
        out_s.append(s)
        out_r.append(ratios)
    return np.concatenate(out_s), np.concatenate(out_r)


def _adjust_handover_d_n(states: FloatArray, running: NDArray[np.intp]) -> FloatArray | None:
    """Mean d^n (3,) [m] over the rows where the teacher handed over from adjust (1) to contact
    (2) with d^n valid (``running``: the teacher's primitive per row); None where it never did."""
    dns, dn_flag = BlendingState.vector_slice("d_n")
    adjust = running == 1
    handed = np.flatnonzero(adjust[:-1] & (running[1:] == 2)) + 1
    handed = handed[states[handed, dn_flag] > 0]
    return states[handed, dns].mean(axis=0) if len(handed) else None


def _push_farther(
    s: FloatArray,
    adjust: NDArray[np.bool_],
    handover_n: FloatArray | None,
    offset_m: float,
    rng: np.random.Generator,
) -> None:
    """In the ``adjust`` rows of ``s`` (in place), d^n pushed away from its hand-over point
    ``handover_n`` (3,) [m] by up to ``offset_m`` [m] per axis: farther off, still adjust."""
    if handover_n is None or offset_m <= 0:
        return
    dns, dn_flag = BlendingState.vector_slice("d_n")
    on = adjust & (s[:, dn_flag] > 0)
    o = rng.uniform(-offset_m, offset_m, (int(on.sum()), 3))
    a = s[on, dns] - handover_n
    sign = np.where(((a + o) ** 2).sum(1) >= ((a - o) ** 2).sum(1), 1.0, -1.0)
    s[on, dns] += sign[:, None] * o


def _move_plane(
    s: FloatArray,
    rows: NDArray[np.bool_],
    box: str,
    dist: str | None,
    cfg: StateBlendConfig,
    rng: np.random.Generator,
) -> None:
    """In ``rows`` of ``s`` (in place), where valid: the ``box`` entry's size scaled by a factor in
    [0.5, 1.5]; with ``dist``, the box's centre also shifted by up to ``cfg.geometry_box_px``
    [px] and the ``dist`` entry offset by up to ``cfg.geometry_offset_m`` [m] per axis."""
    bs, bflag = BlendingState.vector_slice(box)
    on_b = rows & (s[:, bflag] > 0)
    s[on_b, bs.start + 2 : bs.stop] *= rng.uniform(0.5, 1.5)
    if dist is None:
        return
    ds, dflag = BlendingState.vector_slice(dist)
    s[on_b, bs.start : bs.start + 2] += rng.uniform(-cfg.geometry_box_px, cfg.geometry_box_px, 2)
    s[rows & (s[:, dflag] > 0), ds] += rng.uniform(-cfg.geometry_offset_m, cfg.geometry_offset_m, 3)


def _lose(s: FloatArray, rows: NDArray[np.bool_], names: tuple[str, ...]) -> None:
    """The entries ``names`` lost (values and validity flags zeroed) in ``rows`` of ``s`` (in place)."""
    for name in names:
        values, flag = BlendingState.vector_slice(name)
        s[rows, values] = 0.0
        s[rows, flag] = 0.0


def _vary_unread(s: FloatArray, final: NDArray[np.bool_], reach: NDArray[np.bool_], rng: np.random.Generator) -> None:
    """What the hand-over rule does not read, varied in ``s`` (in place): f_c [N] in the ``final``
    rows (a random rotation, a scale in [1/3, 3], noise up to 8 N per axis and row); reach's
    phase past ``reach`` (frozen once it is past) lowered to a draw in [0.4, 1] where higher."""
    n_entries = BlendingState.size()
    fs, f_flag = BlendingState.vector_slice("f_c")
    on = final & (s[:, f_flag] > 0)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    scale = math.exp(rng.uniform(-math.log(3.0), math.log(3.0)))
    s[on, fs] = s[on, fs] @ (q * np.sign(np.diag(r))).T * scale + rng.uniform(-8.0, 8.0, (int(on.sum()), 3))
    if s.shape[1] > n_entries:  # the primitives' phases; reach's is frozen once it is past
        s[~reach, n_entries] = np.minimum(s[~reach, n_entries], rng.uniform(0.4, 1.0))


def _imitate(imitation: Imitation, cfg: StateBlendConfig) -> float:
    """Fit the actor to the teacher (``cfg.bc_steps``), set its exploration σ; returns the
    final total-variation distance."""
    for _ in range(cfg.bc_steps):
        imitation.step()
    with torch.no_grad():
        torch.nn.init.zeros_(imitation.actor.log_std.weight)
        torch.nn.init.constant_(imitation.actor.log_std.bias, cfg.bc_log_std)
    return imitation.distance()


def warm_start(agent: SAC, imitated: tuple[FloatArray, FloatArray], cfg: StateBlendConfig, seed: int) -> float:
    """Normalise the agent's inputs on the imitation states, fit its actor to the teacher
    (:func:`_imitate`), warm its critics up with the actor held; returns the imitation's final
    total-variation distance."""
    st = imitated[0]
    agent.set_normalization(st.mean(axis=0), np.maximum(st.std(axis=0), 1e-2))
    bc_tv = _imitate(Imitation(agent, *imitated, cfg.bc_lr, seed), cfg)
    for _ in range(cfg.critic_warmup):
        agent.update(update_actor=False)
    return bc_tv
