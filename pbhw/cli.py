"""The ``pbhw`` command line.

pbhw demo                      closed-loop reaching demo on the sim rig (the main job for now)
pbhw sim export --task T --out DIR
pbhw bench control|sim|render [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from pbhw.errors import PbhwError
from pbhw.rig_config import TASKS


def _cmd_demo(args: argparse.Namespace) -> int:
    from pbhw.demo import run_demo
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
    from pbhw.sensing_check import sensing_check

    figures = sensing_check(task=args.task, seed=args.seed)
    _write_json(figures, args.json)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from pbhw.bench import BENCHMARKS

    figures = BENCHMARKS[args.which]()
    width = max(len(k) for k in figures)
    print(f"pbhw bench {args.which}")
    for key, value in figures.items():
        print(f"  {key:<{width}}  {value:12.3f}")
    _write_json(figures, args.json)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pbhw",
        description="Sim-to-real hardware interface stack for contact-rich manipulation "
        "(Franka + finger vision + reward sensors).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="closed-loop reaching demo on the sim rig, with tracking figures")
    demo.add_argument("--task", choices=TASKS, default=None, help="task scene (default: from config)")
    demo.add_argument("--seed", type=int, default=None, help="seed of the start pose and targets")
    demo.add_argument("--targets", type=int, default=4, help="number of Cartesian targets (default 4)")
    demo.add_argument("--config", default=None, help="rig config file (default: the shipped sim rig)")
    demo.add_argument(
        "--max-error-mm", type=float, default=2.0, help="exit non-zero if a final error exceeds this (default 2)"
    )
    demo.set_defaults(func=_cmd_demo)

    sim = sub.add_parser("sim", help="simulation utilities")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True)
    export = sim_sub.add_parser("export", help="write a task's scene.xml and the arm's arm.xml")
    export.add_argument("--task", required=True, choices=TASKS)
    export.add_argument("--out", required=True, type=Path, help="output folder")
    export.set_defaults(func=_cmd_sim_export)

    sensing = sub.add_parser("sensing", help="the sensing pipeline (detection, triangulation, LED, p_c)")
    sensing_sub = sensing.add_subparsers(dest="sensing_command", required=True)
    check = sensing_sub.add_parser(
        "check", help="scripted approach-and-touch in sim; errors against ground truth and processing time"
    )
    check.add_argument("--task", choices=TASKS, default="open_cap")
    check.add_argument("--seed", type=int, default=0)
    check.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    check.set_defaults(func=_cmd_sensing_check)

    bench = sub.add_parser("bench", help="benchmarks (medians and ratios to a same-run baseline)")
    bench.add_argument("which", choices=("control", "sim", "render"))
    bench.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    bench.set_defaults(func=_cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    try:
        return int(args.func(args))
    except PbhwError as exc:
        print(f"pbhw: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pbhw: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
