"""The `gbpswarm` command: a thin layer over sim.scenario and sim.runner."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tqdm import tqdm

from .field import FieldError
from .runner import RunResult, run_scenario
from .scenario import Scenario, ScenarioError, load_scenario, parse_set_option, with_overrides

EXIT_BAD_INPUT = 2

RUN_FLAGS = {
    "robots": "robots.count",
    "comm_radius": "radio.comm_radius_m",
    "formation": "robots.formation",
    "alpha": "radio.alpha",
    "duration": "run.duration_s",
    "seed": "scenario.seed",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gbpswarm",
        description="Distributed multi-robot exploration and consensus by Gaussian Belief Propagation.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    run = commands.add_parser(
        "run",
        help="run one scenario file",
        description=(
            "Run one scenario (a TOML file, e.g. scenarios/exploration.toml) in this process, "
            "show a progress bar and print a summary. Flags override the file's values; "
            "--set overrides any value, e.g. --set planning.sigma_dynamics=0.2."
        ),
    )
    run.add_argument("scenario", type=Path, help="scenario TOML file")
    run.add_argument("--robots", type=int, metavar="N", help="number of robots N_R (robots.count)")
    run.add_argument("--comm-radius", type=float, metavar="M", help="communication radius r_C in metres (radio.comm_radius_m)")
    run.add_argument("--formation", choices=("corner", "random"), help="start in one corner or at random (robots.formation)")
    run.add_argument("--alpha", type=float, metavar="A", help="communication-failure fraction, 0 to 1 (radio.alpha)")
    run.add_argument("--duration", type=float, metavar="S", help="simulated seconds to run (run.duration_s)")
    run.add_argument("--seed", type=int, metavar="K", help="seed of every random draw (scenario.seed)")
    run.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override any scenario value; repeatable"
    )
    run.add_argument("--out", type=Path, metavar="DIR", help="write summary.json, timeseries.csv and trajectories.csv here")
    run.add_argument("--force", action="store_true", help="replace the results already in --out")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    scenario = load_scenario(args.scenario)
    overrides = {key: getattr(args, flag) for flag, key in RUN_FLAGS.items() if getattr(args, flag) is not None}
    for text in args.set:
        key, value = parse_set_option(text)
        overrides[key] = value
    return with_overrides(scenario, overrides) if overrides else scenario


def run_command(args: argparse.Namespace) -> int:
    scenario = scenario_from_args(args)
    if args.out is not None and (args.out / "summary.json").exists() and not args.force:
        print(f"gbpswarm: {args.out} already holds a result; pass --force to replace it", file=sys.stderr)
        return EXIT_BAD_INPUT
    duration = scenario.run.duration_s
    with tqdm(total=duration, unit="sim s", disable=args.quiet, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}{postfix}]") as bar:

        def progress(time_s, sample):
            bar.update(time_s - bar.n)
            bar.set_postfix(coverage=f"{sample.coverage:.3f}", rms=f"{sample.rms:.3f}", refresh=False)

        result = run_scenario(scenario, progress)
    if args.out is not None:
        result.write(args.out)
    print(summary_table(result))
    if args.out is not None:
        print(f"results written to {args.out}/")
    return 0


def summary_table(result: RunResult) -> str:
    s = result.summary

    def show(value, unit=""):
        if value is None:
            return "not reached"
        if isinstance(value, float):
            return f"{value:.4g}{unit}"
        return f"{value}{unit}"

    rows = [
        ("scenario", s["scenario_name"]),
        ("task", s["task"]),
        ("robots", show(s["n_robots"])),
        ("formation", s["formation"]),
        ("comm radius", show(s["comm_radius_m"], " m")),
        ("alpha", show(s["alpha"])),
        ("seed", show(s["seed"])),
        ("simulated", show(s["duration_s"], " s")),
        ("coverage time", show(s["coverage_time_s"], " s")),
        ("coverage final", show(s["coverage_final"])),
        ("RMS psi final", show(s["rms_final"])),
    ]
    if s["task"] == "source_seeking":
        rows += [("completion time", show(s["completion_time_s"], " s")), ("found fraction", show(s["found_fraction_final"]))]
    rows += [
        ("collisions", show(s["collisions"])),
        ("min separation", show(s["min_separation_m"], " m")),
        ("messages sent", show(s["messages_sent"])),
        ("bytes sent", show(s["bytes_sent"])),
        ("messages dropped", show(s["messages_dropped"])),
        ("messages rejected", show(s["messages_rejected"])),
        ("wall time", show(s["wall_time_s"], " s")),
        ("sim speed", show(s["sim_speed"], " sim s / wall s")),
    ]
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "run":
            return run_command(args)
    except (ScenarioError, FieldError) as error:
        print(f"gbpswarm: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("gbpswarm: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
