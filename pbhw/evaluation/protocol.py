"""The evaluation trial protocol: one trial, the same code on the sim and the bench rig.

1. **start**: the fingertip start drawn uniformly in the start cube, seeded by (run seed,
   trial index) only: every method and worker sees the same starts;
2. **move** there along a minimum-jerk path (OSC through the safety layer), then settle;
3. **reset check** on the reward sensor (cap and dial below 10 deg, breaker off);
4. **policy**: s_t at the policy rate, masked by the ablation; success is the task's rule on
   the reward readings (:mod:`pbhw.tasks`), held for ``success_hold_s``, or the trial ends at
   ``time_limit_s``;
5. **retract**, and 6. **record**: the trial log closed durably with the outcome.

Missing reward readings are waited out for ``stale_reward_s`` (a success hold restarts); a
longer gap is a ``sensor_fault``. A reflex, an arm error or a safety stop ends the trial as a
failure with its cause; the arm is recovered and retracted so the run goes on. An interrupt
brakes the arm and raises :class:`TrialInterruptedError` without writing the log. In full:
docs/evaluation_runs.md, "One trial".

This module holds the protocol's definitions (its parameters, the trial spec and record, the
seeds and starts); :mod:`pbhw.evaluation.trial_runner` runs it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from pbhw.config import check, param
from pbhw.control.workspace import sample_in_cube
from pbhw.errors import ConfigError, PbhwError
from pbhw.evaluation.metrics import TrialOutcome
from pbhw.rig_config import FaultConfig
from pbhw.samples import FloatArray

PHASES = ("move", "reset", "policy", "recover", "retract", "brake")
CAUSES = ("", "reflex", "arm_error", "safety_stop", "sensor_fault", "timeout", "reset_failed")


class TrialInterruptedError(PbhwError):
    """The trial was stopped by an interrupt (Ctrl-C); the arm was braked; nothing recorded."""


class TrialAbortError(PbhwError):
    """Ends the trial as a failure with one of :data:`CAUSES` (internal to the protocol: the
    trial runner raises and catches it)."""

    def __init__(self, cause: str, detail: str) -> None:
        super().__init__(f"{cause}: {detail}")
        self.cause = cause
        self.detail = detail


@dataclass(frozen=True)
class ProtocolConfig:
    """Timing and motion parameters of the protocol (times in [s], lengths in [m]), validated on
    construction: a value out of its range (NaN included) is a ConfigError naming the field
    (``protocol.time_limit_s``) and the range.

    Attributes:
        policy_period_s: Period of sensing + policy steps (the torque loop runs every tick).
        time_limit_s: Policy phase time limit.
        success_hold_s: How long the success rule must hold on the reward readings.
        move_speed_m_s: Peak speed of the move to the start (sets the min-jerk duration).
        min_move_s: Shortest move duration.
        settle_s: Hold at the start before the reset check.
        retract_m: Lift after the policy phase.
        retract_s: Duration of the lift.
        reset_timeout_s: Bench: how long to wait for the operator to reset the object.
        stale_reward_s: How long the reward readings may be missing (stale, or the link down
            while the driver reconnects) before it is a sensor fault; long enough for a board
            to boot or a cable to be re-plugged, short against a trial.
        brake_s: Longest braking phase.
        kp_per_s2, kd_per_s: Path-tracking gains of the move and retract phases.
    """

    policy_period_s: float = param(0.01, bounds=(0.001, 1.0))
    time_limit_s: float = param(10.0, bounds=(0.01, 3600.0))
    success_hold_s: float = param(0.5, bounds=(0.0, 60.0))
    move_speed_m_s: float = param(0.25, bounds=(0.01, 1.0))
    min_move_s: float = param(1.0, bounds=(0.1, 60.0))
    settle_s: float = param(0.2, bounds=(0.0, 10.0))
    retract_m: float = param(0.05, bounds=(0.0, 0.3))
    retract_s: float = param(0.5, bounds=(0.05, 10.0))
    reset_timeout_s: float = param(120.0, bounds=(1.0, 3600.0))
    stale_reward_s: float = param(1.0, bounds=(0.01, 60.0))
    brake_s: float = param(1.0, bounds=(0.01, 10.0))
    kp_per_s2: float = param(100.0, bounds=(0.0, 1e4))
    kd_per_s: float = param(20.0, bounds=(0.0, 1e3))

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"protocol.{f.name}", f"expected a number, got {value!r}")
        check(self, "protocol")


@dataclass(frozen=True)
class TrialSpec:
    """Everything that defines one trial (picklable: it is what a worker receives).

    Attributes:
        task, method, ablation: The group the trial belongs to (ablation as a mask string).
        index: Trial index within the group.
        run_seed: The run's seed; the trial's seeds derive from (run_seed, index).
        rig: ``"sim"``, ``"bench"`` or a rig config file.
        log_path: The trial's HDF5 log.
        protocol: Protocol parameters.
        faults: Mock faults injected into this trial only (sim; times from the trial start).
        policies_dir: Where trained policy artifacts live (None: the shipped ones).
        calibration_dir: Camera calibrations (None: sim writes ground-truth ones to a temp dir).
        run_fingerprint: The fingerprint of the run the trial belongs to (written into its log,
            so a resumed run recognises a log of another run).
    """

    task: str
    method: str
    ablation: str
    index: int
    run_seed: int
    rig: str
    log_path: str
    protocol: ProtocolConfig = field(default_factory=ProtocolConfig)
    faults: tuple[FaultConfig, ...] = ()
    policies_dir: str | None = None
    calibration_dir: str | None = None
    run_fingerprint: str = ""

    @property
    def trial_seed(self) -> int:
        """The trial's seed (rig noise, policy), from (run_seed, index) only."""
        return trial_seed(self.run_seed, self.index)

    @property
    def key(self) -> str:
        return trial_key(self.task, self.method, self.ablation, self.index)


@dataclass(frozen=True)
class TrialRecord:
    """What a finished trial returns (and its log's attrs hold).

    Attributes:
        key: ``task/method/ablation/index``.
        outcome: Success, duration [s], max |acceleration| per axis [m/s^2], cause.
        detail: Human-readable detail of the cause.
        log_path: The written log.
        wall_s: Wall-clock time the trial took [s].
        sim_s: Rig time the trial took [s].
        arm_recovered: False when the arm could not be recovered after the failure (it kept
            faulting while braking): the trial is recorded as failed; a sim run goes on with
            the next trial's fresh rig, a bench run stops for the operator.
    """

    key: str
    outcome: TrialOutcome
    detail: str
    log_path: str
    wall_s: float
    sim_s: float
    arm_recovered: bool = True


def trial_seed(run_seed: int, index: int) -> int:
    """A 63-bit seed from the run seed and the trial index."""
    return int(np.random.SeedSequence([run_seed, index]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def trial_key(task: str, method: str, ablation: str, index: int) -> str:
    return f"{task}/{method}/{ablation}/{index}"


def start_position(center_m: FloatArray, size_m: float, run_seed: int, index: int) -> FloatArray:
    """The trial's start position (3,) [m], uniform in the cube, from (run_seed, index)."""
    rng = np.random.default_rng(np.random.SeedSequence([run_seed, index, 0x5747]))
    return sample_in_cube(np.asarray(center_m, dtype=float), size_m, rng)[0]
