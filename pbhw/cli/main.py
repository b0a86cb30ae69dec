"""The ``pbhw`` command line.

pbhw eval [--rig sim|bench] [--task T|all] [--method M|all] [--trials N] [--out DIR | --resume DIR]
                               the main job: with no options, blend-state on open_cap, 25 sim trials
pbhw demo                      closed-loop reaching demo on the sim rig
pbhw sim export --task T --out DIR
pbhw bench control|sim|render [--json PATH]
pbhw train [skills] --task T|all --method M|all [--seed S] [--episodes N] [--out DIR] [--resume]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from pbhw import __version__
from pbhw.errors import PbhwError
from pbhw.tasks import TASKS


def _cmd_demo(args: argparse.Namespace) -> int:
    from pbhw.cli.demo import run_demo
    from pbhw.rig import open_rig

    with open_rig(args.config or "sim", task=args.task, seed=args.seed) as rig:
        results = run_demo(rig, n_targets=args.targets)
    worst = max(r.final_error_mm for r in results)
    return 0 if worst < args.max_error_mm else 1


def _cmd_sim_export(args: argparse.Namespace) -> int:
    from pbhw.sim.scene import export_scene

    scene, arm = export_scene(args.task, args.out)
    print(f"wrote {scene} (task scene) and {arm} (arm model, as loaded by Pinocchio)")
    return 0


def _write_json(figures: dict[str, float], path: Path | None) -> None:
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(figures, indent=2) + "\n")
        print(f"wrote {path}")


def _cmd_sensing_check(args: argparse.Namespace) -> int:
    from pbhw.evaluation.sensing_check import all_targets_met, sensing_checks

    by_task = sensing_checks(args.task, seed=args.seed)
    if args.task != "all":
        _write_json(by_task[args.task], args.json)
    elif args.json:  # the figures per task
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(by_task, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0 if all_targets_met(by_task) else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from pbhw.cli.bench import BENCHMARKS

    figures = BENCHMARKS[args.which]()
    width = max(len(k) for k in figures)
    print(f"pbhw bench {args.which}")
    for key, value in figures.items():
        print(f"  {key:<{width}}  {value:12.3f}")
    _write_json(figures, args.json)
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from pbhw.evaluation.protocol import ProtocolConfig
    from pbhw.evaluation.runner import make_config, parse_fault, run_evaluation

    protocol = ProtocolConfig(
        time_limit_s=args.time_limit, success_hold_s=args.success_hold, policy_period_s=args.policy_period
    )
    run_options = (args.task, args.method, args.trials, args.seed, args.ablation, args.fault, args.rig)
    if args.resume is not None:
        if args.out is not None:
            print("pbhw: error: give either --out (a new run) or --resume (an existing one)", file=sys.stderr)
            return 2
        config = None
        if any(o is not None for o in run_options):
            config = make_config(
                rig=args.rig or "sim", tasks=args.task or ["open_cap"], methods=args.method or ["blend-state"],
                ablations=args.ablation or ["all"], trials=25 if args.trials is None else args.trials,
                seed=args.seed or 0, protocol=protocol, faults=tuple(parse_fault(f) for f in args.fault or ()),
                policies_dir=args.policies, calibration_dir=args.calibration,
            )  # fmt: skip
        run_evaluation(config, resume=args.resume, workers=args.workers, ray_address=args.ray, quiet=args.quiet)
        return 0
    config = make_config(
        rig=args.rig or "sim", tasks=args.task or ["open_cap"], methods=args.method or ["blend-state"],
        ablations=args.ablation or ["all"], trials=25 if args.trials is None else args.trials,
        seed=args.seed or 0, protocol=protocol, faults=tuple(parse_fault(f) for f in args.fault or ()),
        policies_dir=args.policies, calibration_dir=args.calibration,
    )  # fmt: skip
    if args.out is None:
        # The default folder is named after the run's fingerprint: if it is there, it is this
        # very run (same options, same policy artifacts): continue it, or just report it again.
        out = Path("out") / "eval" / config.fingerprint
        if (out / "manifest.json").exists():
            run_evaluation(config, resume=out, workers=args.workers, ray_address=args.ray, quiet=args.quiet)
            return 0
    else:
        out = args.out
    run_evaluation(config, out, workers=args.workers, ray_address=args.ray, quiet=args.quiet)
    return 0


def _add_demo_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``pbhw demo``."""
    demo = sub.add_parser("demo", help="closed-loop reaching demo on the sim rig, with tracking figures")
    demo.add_argument("--task", choices=TASKS, default=None, help="task scene (default: from config)")
    demo.add_argument("--seed", type=int, default=None, help="seed of the start pose and targets")
    demo.add_argument("--targets", type=int, default=4, help="number of Cartesian targets (default 4)")
    demo.add_argument("--config", default=None, help="rig config file (default: the shipped sim rig)")
    demo.add_argument(
        "--max-error-mm", type=float, default=2.0, help="exit non-zero if a final error exceeds this (default 2)"
    )
    demo.set_defaults(func=_cmd_demo)


def _add_sim_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``pbhw sim export``."""
    sim = sub.add_parser("sim", help="simulation utilities")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True)
    export = sim_sub.add_parser(
        "export",
        help="write a task's scene.xml and the arm's arm.xml",
        description="Write the MJCF that the sim rig loads: OUT/scene.xml (the task's scene, the arm, both "
        "cameras and the task object) and OUT/arm.xml (the arm alone, the file Pinocchio loads), e.g. to "
        "open in MuJoCo's viewer (python -m mujoco.viewer --mjcf OUT/scene.xml).",
    )
    export.add_argument("--task", required=True, choices=TASKS, help="the task whose scene is written")
    export.add_argument("--out", required=True, type=Path, help="output folder (created if missing)")
    export.set_defaults(func=_cmd_sim_export)


def _add_sensing_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``pbhw sensing check``."""
    sensing = sub.add_parser("sensing", help="the sensing pipeline (detection, triangulation, LED, p_c)")
    sensing_sub = sensing.add_subparsers(dest="sensing_command", required=True)
    check = sensing_sub.add_parser(
        "check",
        help="scripted approach-and-touch in sim; errors against ground truth and processing time, each target "
        "passed or failed (exit 1 if any fails)",
    )
    check.add_argument(
        "--task", choices=(*TASKS, "all"), default="open_cap", help="a task, or all (every target per task)"
    )
    check.add_argument("--seed", type=int, default=0)
    check.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    check.set_defaults(func=_cmd_sensing_check)


def _add_bench_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``pbhw bench``."""
    bench = sub.add_parser("bench", help="benchmarks (medians and ratios to a same-run baseline)")
    bench.add_argument("which", choices=("control", "sim", "render", "breakdown"),
                       help="control: the inner tick; sim: closed-loop throughput; render: camera frames; "
                       "breakdown: one trial's simulated second by component")  # fmt: skip
    bench.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    bench.set_defaults(func=_cmd_bench)


def _add_eval_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``pbhw eval``."""
    ev = sub.add_parser(
        "eval",
        help="the N-trial evaluation (success from the reward sensors, Table II metrics, logs, report)",
        description="Run the evaluation protocol for every task x method x ablation; write per-trial "
        "HDF5 logs, a manifest, results.json, report.md and plots into the run directory. The run folder, "
        "resuming and the fault drills: docs/evaluation_runs.md.",
    )
    ev.add_argument("--rig", default=None, help="sim (default), bench, or a rig config file")
    ev.add_argument("--task", action="append", default=None, metavar="TASK",
                    help=f"{'|'.join(TASKS)}|all (repeatable; default open_cap)")  # fmt: skip
    ev.add_argument("--method", action="append", default=None, metavar="METHOD",
                    help="baseline1|baseline2|blend-time|blend-state|no-blend|all, or scripted (an expert "
        "reference); repeatable; default blend-state")  # fmt: skip
    ev.add_argument(
        "--trials", type=int, default=None, metavar="N", help="trials per task x method x ablation (default 25)"
    )
    ev.add_argument("--seed", type=int, default=None, help="run seed (default 0)")
    ev.add_argument("--ablation", action="append", default=None, metavar="MASK",
                    help="s_t entries the policy sees: all, 'b^f,f_c,p_c' or '-p_c' (repeatable)")  # fmt: skip
    ev.add_argument("--out", type=Path, default=None, help="new run directory (default out/eval/<fingerprint>)")
    ev.add_argument("--resume", type=Path, default=None, metavar="DIR",
                    help="continue the interrupted run in DIR (refused if its inputs or code changed)")  # fmt: skip
    ev.add_argument("--workers", type=int, default=None, metavar="N",
                    help="sim worker processes (default: one per CPU; the bench runs one trial at a time)")  # fmt: skip
    ev.add_argument("--ray", default=None, metavar="ADDRESS", help="run the sim trials on this Ray cluster")
    ev.add_argument(
        "--time-limit", type=float, default=10.0, metavar="S", help="policy time limit per trial [s] (default 10)"
    )
    ev.add_argument(
        "--success-hold", type=float, default=0.5, metavar="S", help="success must hold this long [s] (default 0.5)"
    )
    ev.add_argument(
        "--policy-period", type=float, default=0.01, metavar="S", help="sensing + policy period [s] (default 0.01)"
    )
    ev.add_argument("--policies", default=None, metavar="DIR", help="trained policy artifacts (default: shipped)")
    ev.add_argument("--calibration", default=None, metavar="DIR",
                    help="pbhw calibrate's folder; needed on the bench; on sim a missing camera file comes from "
                    "the simulator's ground truth (default)")  # fmt: skip
    ev.add_argument("--fault", action="append", default=None, metavar="SPEC",
                    help="sim drill, TRIAL:DEVICE:KIND[:START_S[:DURATION_S]][:K=V]: a mock fault in trial TRIAL "
                    "of every group (repeatable), e.g. 0:finger_camera:late:2.0:1.0:delay_s=0.05")  # fmt: skip
    ev.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    ev.set_defaults(func=_cmd_eval)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pbhw",
        description="Sim-to-real hardware interface stack for contact-rich manipulation "
        "(Franka + finger vision + reward sensors).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    parser.add_argument("--version", action="version", version=f"pbhw {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    for add in (_add_demo_parser, _add_sim_parser, _add_sensing_parser, _add_bench_parser, _add_eval_parser):
        add(sub)

    from pbhw.cli.train import add_train_parser

    add_train_parser(sub)

    from pbhw.calibration.calibrate_cli import add_calibrate_parser

    add_calibrate_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from pbhw.provenance import record_cli_invocation

    record_cli_invocation(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    if args.command == "train" and not args.verbose:
        # Each episode's safety interventions are counted in its result (and the curve); one
        # warning per rate-limited tick would bury the progress bars.
        logging.getLogger("pbhw.control.safety").setLevel(logging.ERROR)
    try:
        return int(args.func(args))
    except PbhwError as exc:
        from pbhw.evaluation.runner import EvalInterruptedError

        if isinstance(exc, EvalInterruptedError):
            print(f"pbhw: {exc}", file=sys.stderr)
            return 130
        print(f"pbhw: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pbhw: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
