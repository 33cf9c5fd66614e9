"""The `gbpswarm` command: a thin layer over sim.scenario and sim.run.runner."""

from __future__ import annotations

import argparse
import asyncio
import math
import subprocess
import sys
import time
from pathlib import Path

from tqdm import tqdm

from swarm.config import SHARED_CELLS
from swarm.engine import all_kernels_cached
from transport.zenoh import TlsEndpointError, TransportError, check_endpoint, check_tls_endpoint

from .baselines.hybrid_pso import HybridPSOParams, run_hybrid_pso
from .field import FieldError
from .run.certs import CertificateError, make_certificates
from .run.launch import DEFAULT_LISTEN, DEFAULT_TLS_LISTEN, JOIN_TIMEOUT_S, join, run_distributed
from .run.recorder import HostLost, RunInterrupted
from .run.results import RunResult
from .run.runner import run_scenario
from .run.summary import STEP_WINDOW_S
from .scenario import (
    SHIPPED_DIR, Scenario, ScenarioError, find_scenario, format_ids, load_scenario, parse_ids, parse_set_option, shipped_scenarios,
    with_overrides,
)
from .studies.bench import DEFAULT_ROBOTS, TRANSPORTS, bench_scaling, bench_transport, figures_json, scaling_configs, scaling_table, transport_table
from .studies.cluster import ClusterError
from .studies.experiment import (
    build_scenario, experiment_names, is_done, load_sweep, refuse_other_code, refuse_other_settings, run_sweep, shipped_experiments,
)
from .studies.report import paths_for, write_report
from .view.export import CHANNELS, MCAP_NAME, ExportError, write_mcap
from .view.replay import ReplayError, write_replay
from .view.watch import PortTaken, watch

# Exit codes (README, "Exit codes").
EXIT_RUN_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_HOST_LOST = 3
EXIT_INTERRUPTED = 130

RUN_FLAGS = {
    "robots": "robots.count",
    "comm_radius": "radio.comm_radius_m",
    "formation": "robots.formation",
    "alpha": "faults.alpha",
    "duration": "run.duration_s",
    "seed": "scenario.seed",
    "method": "scenario.method",
    "shared_cells": "information.shared_cells",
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
            "Run one scenario (a shipped one by name, e.g. exploration, or a TOML file), show a progress bar "
            "and print a summary. By default the robots run in a robot-host process that talks to "
            "this launcher over Zenoh on loopback; --transport memory keeps them in this process. "
            "Flags override the file's values; --set overrides any value, e.g. "
            "--set planning.sigma_dynamics=0.2."
        ),
    )
    run.add_argument("scenario", type=find_scenario, help="a shipped scenario's name (`gbpswarm scenarios` lists them) or a scenario TOML file")
    _add_swarm_flags(run)
    run.add_argument(
        "--transport", choices=("zenoh", "memory"), default="zenoh",
        help="zenoh: robot hosts in their own processes over Zenoh (default); memory: all robots in this process, fastest",
    )
    run.add_argument("--processes", type=_positive, default=1, metavar="N", help="robot-host processes (zenoh) or hosts (memory); default 1")
    _add_clock_flags(run)
    run.add_argument(
        "--listen", type=_endpoint, metavar="ENDPOINT",
        help=f"where the hub listens (zenoh; default {DEFAULT_LISTEN}, or {DEFAULT_TLS_LISTEN} with --tls: loopback, a free port)",
    )
    _add_tls_flag(run, "the hub's certificate and key, the authority's (to make one per local host) and the joiners' certificates")

    launch = commands.add_parser(
        "launch",
        help="start a swarm that other terminals or machines join",
        description=(
            "Start a swarm over Zenoh that listens on --listen and hosts the first --local robots "
            "itself; the others are hosted by `gbpswarm join` in other terminals or on other machines. "
            "The run starts once every robot is present."
        ),
    )
    launch.add_argument("scenario", type=find_scenario, help="a shipped scenario's name (`gbpswarm scenarios` lists them) or a scenario TOML file")
    _add_swarm_flags(launch)
    launch.add_argument("--listen", required=True, type=_endpoint, metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447 (or tcp/0.0.0.0:7447 for other machines)")
    launch.add_argument("--local", type=int, default=0, metavar="N", help="robots 0..N-1 run in local processes (default 0)")
    launch.add_argument("--processes", type=_positive, default=1, metavar="K", help="local robot-host processes (default 1)")
    launch.add_argument(
        "--join-timeout", type=float, default=JOIN_TIMEOUT_S, metavar="S",
        help=f"seconds to wait, once the local robots are up, for the others to join before the run fails (default {JOIN_TIMEOUT_S:g})",
    )
    _add_tls_flag(launch, "the hub's certificate and key, the authority's (to make one per local host) and the joiners' certificates")
    _add_clock_flags(launch)

    experiment = commands.add_parser(
        "experiment",
        help="run one of the paper's experiments (a sweep) and write its report",
        description=(
            "Run a shipped sweep (`gbpswarm scenarios` lists them) or a sweep TOML file in worker processes, skipping runs already "
            "in --out, then write results.csv (one row per run), timing.csv, report.md and figures."
        ),
    )
    experiment.add_argument("name", help=f"one of: {', '.join(experiment_names())} (or a sweep .toml file)")
    experiment.add_argument("--seeds", type=_positive, metavar="K", help="seeds per combination (default: the sweep file's)")
    experiment.add_argument("--fields", type=_robot_ids, metavar="LIST", help="Perlin field indices, e.g. 0,1,2 (default: the sweep file's)")
    experiment.add_argument("--jobs", type=_positive, metavar="J", help="worker processes (default: the number of cores)")
    experiment.add_argument(
        "--cluster", metavar="ADDRESS",
        help="run each run as a task on the Dask cluster whose scheduler is at ADDRESS, e.g. tcp://10.0.0.5:8786, instead of in"
        " local processes; the runs' files come back here (needs pip install 'gbpswarm[cluster]')",
    )
    experiment.add_argument("--out", type=Path, metavar="DIR", help="where results go (default runs/NAME)")
    experiment.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a value in every run; repeatable")
    experiment.add_argument("--fault", action="append", default=[], metavar="KIND=VALUE", help="inject a fault in every run, as `run --fault`; repeatable")
    experiment.add_argument(
        "--allow-mixed-code", action="store_true",
        help="resume over finished runs that other code made (another commit or other uncommitted changes); "
        "by default such a sweep is refused, and the report lists the code of its runs either way",
    )

    replay = commands.add_parser(
        "replay",
        help="write DIR/replay.html: a self-contained page that plays a run",
        description="Write DIR/replay.html for a run written with --out DIR: one file, no network, that plays the run "
        "over the true field with paths, plans, goals, radio links, each robot's belief and the coverage and RMS curves.",
    )
    replay.add_argument("directory", type=Path, help="a run directory written by gbpswarm run --out")

    export = commands.add_parser(
        "export",
        help=f"write DIR/{MCAP_NAME}: the run for Foxglove and other MCAP tools",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            f"Write DIR/{MCAP_NAME} for a run written with --out DIR: an MCAP file of Foxglove's schemas (protobuf) in\n"
            "the frame \"world\" (metres, z up), log time = simulated time, that Foxglove opens as a local file.\n"
            "Channels:\n"
            + "".join(f"  {topic:<24} {schema:<25} {what}\n" for topic, (schema, what) in CHANNELS.items())
            + "Needs pip install 'gbpswarm[export]'."
        ),
    )
    export.add_argument("directory", type=Path, help="a run directory written by gbpswarm run --out")
    export.add_argument("--force", action="store_true", help=f"replace DIR/{MCAP_NAME} if it exists")

    report = commands.add_parser("report", help="write report.md and the figures of an experiment directory")
    report.add_argument("directory", type=Path, help="a directory written by gbpswarm experiment")

    bench = commands.add_parser(
        "bench",
        help="measure speed, traffic and memory as the swarm grows",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=(
            "bench [scaling] (the default): run the scenario at each robot count and world size and print one row\n"
            "per configuration: sim speed, wall time per step (p50, p99), wall seconds per simulated second in\n"
            "each layer (information, goal, planning) and in the transport, summed over the robots, messages\n"
            "and bytes per robot per simulated second, and peak resident memory summed over the processes and\n"
            "of each (the launcher first).\n"
            "--robots alone keeps the scenario's density (D = 200 m * sqrt(N / 20) for exploration.toml, rounded\n"
            "to whole cells); --size alone keeps the scenario's robot count; both: every combination.\n"
            "  gbpswarm bench --robots 10,20,50,100 --json before.json\n"
            "  gbpswarm bench --size 200,400 --transport memory,zenoh --processes 1,2\n\n"
            "bench transport: the scenario in memory and over Zenoh with 1, 2, 4, 8 robot-host processes;\n"
            "prints sim speed, messages and megabytes per second and the wall time per step (p50, p99).\n"
            "  gbpswarm bench transport --robots 20 --processes 1,2,4"
        ),
    )
    bench.add_argument("what", nargs="?", choices=("scaling", "transport"), default="scaling",
                       help="scaling (default): robots and world size; transport: memory against Zenoh processes")
    bench.add_argument("--scenario", type=find_scenario, default="exploration", help="scenario name or file (default: the shipped exploration)")
    bench.add_argument(
        "--robots", type=_counts, metavar="LIST",
        help=f"robot counts, e.g. 10,20 (scaling default {','.join(map(str, DEFAULT_ROBOTS))}; transport: one count, default 20)",
    )
    bench.add_argument("--size", type=_sizes, metavar="LIST", help="scaling: world sides D in metres, whole cells, e.g. 200,400 (default: the scenario's density)")
    bench.add_argument("--transport", type=_transports, metavar="LIST", help="scaling: memory, zenoh or memory,zenoh (default memory)")
    bench.add_argument("--processes", type=_counts, metavar="LIST", help="robot-host processes over Zenoh (scaling default 1; transport default 1,2,4,8)")
    bench.add_argument("--duration", type=_seconds, metavar="S", help="simulated seconds per configuration (scaling default 20; transport default 10)")
    bench.add_argument("--json", type=Path, metavar="FILE", help="also write the rows as JSON (a list of objects), e.g. to compare commits")

    watch = commands.add_parser(
        "watch",
        help="watch a running swarm live in the browser",
        description="Join a running swarm over Zenoh as a read-only observer (it never publishes) and serve a live "
        "view on http://127.0.0.1:PORT/ (server-sent events). `gbpswarm run` and `launch` print the endpoint to connect to.",
    )
    watch.add_argument("--connect", required=True, type=_endpoint, metavar="ENDPOINT", help="the swarm's hub, e.g. tcp/127.0.0.1:7447")
    watch.add_argument("--run", metavar="RUN", help="which run, if the hub serves several (default: the first announced)")
    watch.add_argument("--port", type=int, default=8765, metavar="PORT", help="HTTP port on 127.0.0.1 (default 8765; 0: any free)")
    _add_tls_flag(watch, "the watchers' certificate (watch.pem, watch.key)")

    join = commands.add_parser(
        "join",
        help="host some robots of a swarm started by `gbpswarm launch`",
        description="Connect to a launched swarm and host the given robots in this process until the run ends.",
    )
    join.add_argument("--connect", required=True, type=_endpoint, metavar="ENDPOINT", help="the launcher's --listen endpoint, e.g. tcp/127.0.0.1:7447")
    join.add_argument("--robots", required=True, type=_robot_ids, metavar="IDS", help="robot ids, e.g. 3-5 or 3,4,5")
    _add_tls_flag(join, "this host's certificate, robots-IDS.pem and robots-IDS.key")

    commands.add_parser(
        "scenarios",
        help="list the shipped scenarios and experiments",
        description="List the scenarios (`gbpswarm run NAME`) and sweeps (`gbpswarm experiment NAME`) that ship with "
        "gbpswarm, with their descriptions and the folder that holds them: copy a file from there to make your own.",
    )

    certs = commands.add_parser(
        "certs",
        help="make the certificates of an authenticated run (--tls)",
        description=(
            "Make, in DIR, a certificate authority (unless DIR has one), the hub's certificate, the watchers' "
            "and one per --hosts group of robots, for runs with --tls DIR: every link is then TLS with client "
            "certificates, and a host may publish only on the keys of the robots its certificate names. Keep "
            "ca.key on the launcher's machine; give each joining machine ca.pem and its host's two files."
        ),
    )
    certs.add_argument("directory", type=Path, metavar="DIR", help="where the certificates go")
    certs.add_argument("--hosts", nargs="*", type=_robot_ids, default=[], metavar="IDS",
                       help="one certificate per group of robots a joining host will host, e.g. --hosts 10-19 20-29")
    certs.add_argument("--hub-address", nargs="*", default=[], metavar="ADDRESS",
                       help="names or IP addresses the launcher is reached at from other machines (loopback is always in)")
    return parser


def _add_tls_flag(parser: argparse.ArgumentParser, holds: str) -> None:
    parser.add_argument(
        "--tls", type=Path, metavar="DIR",
        help=f"authenticate every link (tls/ endpoints) with the certificates in DIR, made by `gbpswarm certs`: ca.pem and {holds}",
    )


def _add_clock_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--clock", choices=("lockstep", "realtime"), default="lockstep",
        help="lockstep (default): a step uses exactly the previous step's messages, results depend only on the seed; "
        "realtime: robots run on the wall clock and use messages as they arrive",
    )
    parser.add_argument("--speed", type=float, default=1.0, metavar="X", help="realtime: run the world X times faster than real time (default 1)")


def _realtime_speed(args: argparse.Namespace) -> float | None:
    if args.clock == "lockstep":
        return None
    if not args.speed > 0:
        raise ScenarioError("command line", "--speed", args.speed, "a number above 0")
    return args.speed


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text} is not a whole number of at least 1")
    return value


def _id_list(text: str, minimum: int, example: str) -> list[int]:
    """'3-5', '3,4,5' or '1,4-6' (sorted, no repeats), every value at least `minimum`."""
    try:
        ids = parse_ids(text)
    except ValueError:
        ids = []
    if not ids or ids[0] < minimum:
        raise argparse.ArgumentTypeError(f"{text!r} is not {example}")
    return ids


def _robot_ids(text: str) -> list[int]:
    return _id_list(text, 0, "a list of ids such as 3-5 or 3,4,5")


def _counts(text: str) -> list[int]:
    return _id_list(text, 1, "a list of whole numbers of at least 1, such as 10,20,50")


def _sizes(text: str) -> list[float]:
    """'200,400': world sides in metres, in increasing order."""
    try:
        sizes = sorted({float(part) for part in text.split(",")})
    except ValueError:
        sizes = []
    if not sizes or not all(0 < size < math.inf for size in sizes):
        raise argparse.ArgumentTypeError(f"{text!r} is not a list of sizes in metres above 0, such as 200,400")
    return sizes


def _transports(text: str) -> list[str]:
    names = [part.strip() for part in text.split(",")]
    if not names or any(name not in TRANSPORTS for name in names):
        raise argparse.ArgumentTypeError(f"{text!r} is not memory, zenoh or memory,zenoh")
    return list(dict.fromkeys(names))


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds above 0")
    return value


def _add_swarm_flags(run: argparse.ArgumentParser) -> None:
    """The flags that pick and override a scenario, and where the results go."""
    run.add_argument("--robots", type=int, metavar="N", help="number of robots N_R (robots.count)")
    run.add_argument("--comm-radius", type=float, metavar="M", help="communication radius r_C in metres (radio.comm_radius_m)")
    run.add_argument("--formation", choices=("corner", "random"), help="start in one corner or at random (robots.formation)")
    run.add_argument("--alpha", type=float, metavar="A", help="communication-failure fraction, 0 to 1 (faults.alpha)")
    run.add_argument("--duration", type=float, metavar="S", help="simulated seconds to run (run.duration_s)")
    run.add_argument("--seed", type=int, metavar="K", help="seed of every random draw (scenario.seed)")
    run.add_argument("--method", choices=("gbp", "hybrid-pso"), help="GBP stack or the Hybrid PSO baseline (scenario.method)")
    run.add_argument(
        "--shared-cells", choices=SHARED_CELLS,
        help="which cells robots share (information.shared_cells): news (default) is link and, on every link, the "
        "cells whose psi precision has just more than doubled, so a measurement crosses chains of links; link (the "
        "reference's rule) swaps whole maps in a link's first Information update, then shares the cells within r_C "
        "of either robot of the link; sender shares the cells within r_C of the sender only (the paper's text alone)",
    )
    run.add_argument(
        "--pso-omega", choices=("multiply", "add"), default="multiply",
        help="Hybrid PSO inertia: textbook omega*v (default) or the authors' released omega+v",
    )
    run.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override any scenario value; repeatable"
    )
    run.add_argument(
        "--fault", action="append", default=[], metavar="KIND=VALUE",
        help="inject a fault: alpha=A, drop=P, drop.information=P (or goal, planning), latency.steps=K and "
        "jitter.steps=K (lockstep) or latency.ms=M and jitter.ms=M (realtime), stall.ms=M with stall.robots=IDS "
        "(realtime: those robots' hosts that much slower per batch of rounds), partition.split=K with "
        "partition.start_s=S and partition.end_s=S, crash.robots=IDS with crash.at_s=S and restart.after_s=S; "
        "faulty robots: biased.robots=IDS with bias=B (psi readings offset by B), stuck.robots=IDS (a psi sensor "
        "stuck at the start's value), lying.robots=IDS with lie.psi=V (Information messages claiming psi = V); "
        "repeatable (the [faults] section)",
    )
    run.add_argument("--out", type=Path, metavar="DIR", help="write summary.json, timeseries.csv and trajectories.csv here")
    run.add_argument("--force", action="store_true", help="replace the results already in --out")
    run.add_argument("--quiet", action="store_true", help="no progress bar")


def _set_and_fault_overrides(args: argparse.Namespace) -> dict:
    """--set SECTION.KEY=VALUE and --fault KIND=VALUE (a key of [faults], dots for underscores)."""
    overrides = {}
    for text in args.set:
        key, value = parse_set_option(text)
        overrides[key] = value
    for text in args.fault:
        key, value = parse_set_option(f"faults.{text}")
        overrides["faults." + key.split(".", 1)[1].replace(".", "_")] = value
    return overrides


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    scenario = load_scenario(args.scenario)
    overrides = {key: getattr(args, flag) for flag, key in RUN_FLAGS.items() if getattr(args, flag) is not None}
    overrides.update(_set_and_fault_overrides(args))
    return with_overrides(scenario, overrides) if overrides else scenario


def prepare_kernels() -> None:
    """Compile the GBP kernels before a run if numba's cache may not hold them yet, saying so
    and how long it took, rather than sit at 0 % for the first run's 30 s; once cached,
    nothing. The cache's files only hint (`all_kernels_cached`), so the notice waits until the
    load has taken longer than loading from the cache does (`COMPILE_NOTICE_S`). In a process
    of its own, so that the launcher does not hold numba for a run over Zenoh."""
    if all_kernels_cached():
        return
    started = time.perf_counter()
    load = "from swarm.engine import load_kernels; from transport.codec import compile_check; load_kernels(); compile_check()"
    process = subprocess.Popen([sys.executable, "-c", load])
    try:
        process.wait(timeout=COMPILE_NOTICE_S)
    except subprocess.TimeoutExpired:
        print("compiling the GBP kernels (once: later runs load them from numba's cache)...", file=sys.stderr, flush=True)
        process.wait()
        if process.returncode == 0:
            print(f"compiled the GBP kernels in {time.perf_counter() - started:.1f} s", file=sys.stderr, flush=True)
    if process.returncode != 0:
        raise subprocess.CalledProcessError(process.returncode, [sys.executable, "-c", load])


def lateness_text(summary: dict) -> str:
    """How late a real-time run's rounds were, and why: late rounds that had waited for
    neighbours in other processes (their CPU, or the network's delays), and the others, late
    on their own host's CPU."""
    late, waited = summary["late_rounds_fraction"], summary["waited_rounds_fraction"]
    causes = []
    if waited:
        causes.append(f"{waited:.1%} after waiting for neighbours in other processes that were behind (their CPU, or"
                      " messages the network delayed)")
    if late - waited > LATE_WARNING_FRACTION:
        causes.append(f"{late - waited:.1%} as the hosts' rounds took longer than their time (CPU)")
    return (f"the robots fell behind their clock: {late:.1%} of their rounds started more than a round late, at most"
            f" {summary['longest_late_s']:.3g} simulated s; {'; '.join(causes)}: lower --speed, or spread the robots over"
            " more processes or machines")


# Seconds within which a load of the kernels from numba's cache ends; a longer load compiles.
COMPILE_NOTICE_S = 4.0
# A real-time run whose late rounds are more than this fraction is said to have fallen behind.
LATE_WARNING_FRACTION = 0.01


def run_command(args: argparse.Namespace) -> int:
    scenario = scenario_from_args(args)
    if args.processes > scenario.robots.count:
        print(f"gbpswarm: --processes {args.processes} is more than the {scenario.robots.count} robots", file=sys.stderr)
        return EXIT_BAD_INPUT
    if scenario.scenario.method == "hybrid-pso":
        params = HybridPSOParams.for_world(scenario.world.size_m, scenario.robots.max_speed_mps, omega_mode=args.pso_omega)
        return _run_with_progress(args, scenario, lambda progress: run_hybrid_pso(scenario, params, progress))
    prepare_kernels()
    if args.transport == "memory":
        if args.tls is not None:
            return _bad_input("--tls is for --transport zenoh: in memory, robots do not talk over a network")
        speed = _realtime_speed(args)
        return _run_with_progress(args, scenario, lambda progress: run_scenario(scenario, progress, args.processes, speed))
    speed = _realtime_speed(args)
    listen = args.listen or (DEFAULT_TLS_LISTEN if args.tls is not None else DEFAULT_LISTEN)
    check_tls_endpoint(listen, args.tls is not None)
    watch_tls = f" --tls {args.tls}" if args.tls is not None else ""

    def announce(endpoint, run_name, missing):
        if not args.quiet:
            print(f"run {run_name} on {endpoint}; watch it live: gbpswarm watch --connect {endpoint}{watch_tls}", file=sys.stderr, flush=True)

    return _run_with_progress(
        args,
        scenario,
        lambda progress: run_distributed(
            scenario, args.processes, progress, listen=listen, realtime_speed=speed, announce=announce, tls=args.tls
        ),
    )


def launch_command(args: argparse.Namespace) -> int:
    scenario = scenario_from_args(args)
    prepare_kernels()
    if not 0 <= args.local <= scenario.robots.count:
        print(f"gbpswarm: --local must be from 0 to {scenario.robots.count}", file=sys.stderr)
        return EXIT_BAD_INPUT
    check_tls_endpoint(args.listen, args.tls is not None)
    join_tls = " --tls DIR" if args.tls is not None else ""

    def announce(endpoint, run_name, missing):
        if not missing:
            return
        print(
            f"run {run_name} listens on {endpoint}; waiting for robots {format_ids(missing)}:\n"
            f"  gbpswarm join --connect {endpoint} --robots {format_ids(missing)}{join_tls}",
            file=sys.stderr,
            flush=True,
        )

    processes = min(args.processes, max(1, args.local))
    return _run_with_progress(
        args,
        scenario,
        lambda progress: run_distributed(
            scenario, processes, progress, listen=args.listen, local_robots=args.local, announce=announce,
            realtime_speed=_realtime_speed(args), join_timeout_s=args.join_timeout, tls=args.tls,
        ),
    )


def experiment_command(args: argparse.Namespace) -> int:
    if args.cluster is not None and args.jobs is not None:
        return _bad_input("--jobs is for local processes: with --cluster, the cluster's workers run the sweep")
    sweep = load_sweep(args.name, args.seeds, args.fields, _set_and_fault_overrides(args))
    out = args.out or Path("runs") / sweep.name
    specs = sweep.runs()
    refuse_other_settings(specs, out)
    if not args.allow_mixed_code:
        refuse_other_code(specs, out)
    done = {spec.run_id for spec in specs if is_done(out / "runs" / spec.run_id)}
    print(f"{sweep.name}: {len(specs)} runs ({len(done)} already done) into {out}/", file=sys.stderr)
    started = time.perf_counter()
    durations = {spec.run_id: build_scenario(spec).run.duration_s for spec in specs}
    # The runs already done start the bar filled, and the time left is the runs to go at the
    # sweep's average pace so far (a moving average swings with every heavy step).
    initial = round(sum(durations[run_id] for run_id in done))
    with tqdm(total=round(sum(durations.values())), initial=initial, smoothing=0, unit="sim s", bar_format=SWEEP_BAR) as bar:
        bar.set_postfix_str(f"{len(done)}/{len(durations)} runs")
        results = run_sweep(
            sweep, out, args.jobs, *_sweep_progress(bar, durations, done), allow_mixed_code=args.allow_mixed_code, cluster=args.cluster
        )
    print(f"results: {results} ({time.perf_counter() - started:.0f} s wall)")
    for path in write_report(out):
        print(f"wrote {path}")
    return 0


SWEEP_BAR = "{l_bar}{bar}| {n:.0f}/{total_fmt} sim s [{elapsed}<{remaining}{postfix}]"


def _sweep_progress(bar, durations: dict[str, float], done: set[str]):
    """The two callbacks of `run_sweep` for one bar in simulated seconds over every run: runs
    advance it as they go, and a finished run fills its whole share; the runs `done` before the
    sweep started are already counted in the bar."""
    seen = {run_id: durations[run_id] if run_id in done else 0.0 for run_id in durations}
    finished = [len(done)]

    def advanced(run_id: str, seconds: float) -> None:
        step = min(seconds, durations[run_id]) - seen[run_id]
        if step > 0:
            seen[run_id] += step
            bar.update(step)

    def finished_run(row: dict) -> None:
        if row["run_id"] in done:
            return
        advanced(row["run_id"], durations[row["run_id"]])
        finished[0] += 1
        bar.set_postfix_str(f"{finished[0]}/{len(durations)} runs")

    return finished_run, advanced


def replay_command(args: argparse.Namespace) -> int:
    if not (args.directory / "summary.json").exists():
        print(f"gbpswarm: {args.directory} holds no run; write one with `gbpswarm run SCENARIO --out {args.directory}`", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        print(f"wrote {write_replay(args.directory)}")
    except ReplayError as error:
        return _bad_input(str(error))
    return 0


def export_command(args: argparse.Namespace) -> int:
    try:
        path = write_mcap(args.directory, force=args.force)
    except (ReplayError, ExportError) as error:
        return _bad_input(str(error))
    print(f"wrote {path} ({path.stat().st_size:,} bytes)")
    return 0


def report_command(args: argparse.Namespace) -> int:
    if not (args.directory / "results.csv").exists():
        print(f"gbpswarm: {args.directory} has no results.csv; run `gbpswarm experiment NAME --out {args.directory}` first", file=sys.stderr)
        return EXIT_BAD_INPUT
    for path in write_report(args.directory):
        print(f"wrote {path}")
    return 0


def bench_command(args: argparse.Namespace) -> int:
    return bench_transport_command(args) if args.what == "transport" else bench_scaling_command(args)


def bench_scaling_command(args: argparse.Namespace) -> int:
    transports = args.transport or ["memory"]
    if args.processes is not None and "zenoh" not in transports:
        return _bad_input("--processes counts robot-host processes over Zenoh: add --transport zenoh (or memory,zenoh)")
    scenario = load_scenario(args.scenario)
    configs = scaling_configs(scenario, args.robots, args.size, transports, args.processes or [1], args.duration or 20.0)
    if not configs:
        return _bad_input("no configuration to run: every --processes value is more than the robots")

    def progress(index, total, config):
        print(
            f"[{index + 1}/{total}] {config.robots} robots, {config.size_m:g} m, {config.transport} x{config.processes} ...",
            file=sys.stderr, flush=True,
        )

    rows = bench_scaling(configs, progress)
    print(scaling_table(rows))
    if args.json is not None:
        args.json.write_text(figures_json(rows))
    if len(rows) < len(configs):
        print(f"interrupted: {len(rows)} of {len(configs)} configurations done", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


def bench_transport_command(args: argparse.Namespace) -> int:
    if args.size is not None or args.transport is not None:
        return _bad_input("--size and --transport are for the scaling bench: bench transport tries memory and zenoh itself")
    robots = args.robots or [20]
    if len(robots) > 1:
        return _bad_input(f"bench transport takes one robot count (--robots N), not {len(robots)}")
    overrides = {"robots.count": robots[0], "run.duration_s": args.duration or 10.0}
    scenario = with_overrides(load_scenario(args.scenario), overrides)
    processes = args.processes or [1, 2, 4, 8]
    figures = bench_transport(scenario, processes, lambda t, p: print(f"running {t} x{p} ...", file=sys.stderr, flush=True))
    print(transport_table(figures))
    if args.json is not None:
        args.json.write_text(figures_json(figures))
    return 0


def _endpoint(text: str) -> str:
    try:
        return check_endpoint(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _bad_input(message: str) -> int:
    print(f"gbpswarm: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def watch_command(args: argparse.Namespace) -> int:
    check_tls_endpoint(args.connect, args.tls is not None)
    def ready(url: str) -> None:
        print(f"watching at {url} (Ctrl-C to stop)", flush=True)

    try:
        asyncio.run(watch(args.connect, args.port, args.run, ready=ready, tls=args.tls))
    except PortTaken as error:
        return _bad_input(str(error))
    return 0


def join_command(args: argparse.Namespace) -> int:
    check_tls_endpoint(args.connect, args.tls is not None)
    prepare_kernels()
    print(f"joining the swarm at {args.connect} with robots {format_ids(args.robots)}", file=sys.stderr)
    join(args.connect, args.robots, tls=args.tls)
    print("the run has ended", file=sys.stderr)
    return 0


def scenarios_command(args: argparse.Namespace) -> int:
    for title, use, table in (("scenarios", "gbpswarm run NAME", shipped_scenarios()),
                              ("experiments", "gbpswarm experiment NAME", shipped_experiments())):
        print(f"{title} ({use}):")
        width = max(map(len, table), default=0)
        print("\n".join(f"  {name:<{width}}  {description}" for name, description in table.items()))
    print(f"files: {SHIPPED_DIR} (copy one to make your own)")
    return 0


def certs_command(args: argparse.Namespace) -> int:
    written = make_certificates(args.directory, args.hosts, tuple(args.hub_address))
    print("\n".join(str(path) for path in written))
    hosts = " ".join(format_ids(robots) for robots in args.hosts)
    print(
        f"launch with --tls {args.directory} and a tls/ endpoint; on a joining machine, with ca.pem and its host's"
        f" robots-IDS.pem and .key{f' (IDS: {hosts})' if hosts else ''}: gbpswarm join --connect tls/ADDRESS:PORT --robots IDS"
        f" --tls DIR",
        file=sys.stderr,
    )
    return 0


def _run_with_progress(args: argparse.Namespace, scenario: Scenario, run) -> int:
    if args.out is not None:
        if (args.out / "summary.json").exists() and not args.force:
            return _bad_input(f"{args.out} already holds a result; pass --force to replace it")
        if args.out.exists() and not args.out.is_dir():
            return _bad_input(f"--out {args.out} is a file; name a directory for the results")
        try:
            args.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            return _bad_input(f"--out {args.out}: cannot make the directory ({exc.strerror}); name a directory you can write")
    duration = scenario.run.duration_s
    with tqdm(total=duration, unit="sim s", disable=args.quiet, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}{postfix}]") as bar:

        def progress(time_s, sample):
            bar.update(time_s - bar.n)
            bar.set_postfix(coverage=f"{sample.coverage:.3f}", rms=f"{sample.rms:.3f}", refresh=False)

        result = run(progress)
    if args.out is not None:
        result.write(args.out)
        paths_for(args.out, args.out / "paths.png")
        page = write_replay(args.out)
    print(summary_table(result))
    summary = result.summary
    lost, stopped, at = summary.get("robots_lost", []), summary.get("stopped_by_other_clock", False), summary["duration_s"]
    unreported = summary.get("unreported_step_s")
    if lost:
        print(f"robots {format_ids(lost)} were lost (their host died, left or raised an error) after {at:g} s: the run"
              ' stopped there, its results marked "complete": false', file=sys.stderr)
    elif stopped:
        print(f"another client told the hosts to stop after {at:g} s (a clock record this launcher did not send): the run"
              ' ended there, its results marked "complete": false', file=sys.stderr)
    elif unreported is not None:
        print(f"the hosts ended without reporting every robot's step at {unreported:g} s (reports"
              ' lost, or taken over by another publisher): the run ended there, its results marked "complete": false',
              file=sys.stderr)
    elif not summary["complete"]:
        print(f'interrupted at {at:g} s: the results so far are marked "complete": false', file=sys.stderr)
    late = summary.get("late_rounds_fraction")
    if late is not None and late > LATE_WARNING_FRACTION:
        print(f"gbpswarm: warning: {lateness_text(summary)}", file=sys.stderr)
    if args.out is not None:
        print(f"results written to {args.out}/; open {page} in a browser to play the run")
    if summary["complete"]:
        return 0
    return EXIT_HOST_LOST if lost else EXIT_RUN_FAILED if stopped or unreported is not None else EXIT_INTERRUPTED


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
        ("method", s["method"]),
        ("robots", show(s["n_robots"])),
        ("formation", s["formation"]),
        ("comm radius", show(s["comm_radius_m"], " m")),
        ("alpha", show(s["alpha"])),
        ("seed", show(s["seed"])),
        ("simulated", show(s["duration_s"], " s")),
        ("coverage time", show(s["coverage_time_s"], " s")),
        ("swarm coverage time", show(s["swarm_coverage_time_s"], " s")),
        ("coverage final", show(s["coverage_final"])),
        ("RMS psi final", show(s["rms_final"])),
    ]
    if s["task"] == "source_seeking":
        rows += [("completion time", show(s["completion_time_s"], " s")), ("found fraction", show(s["found_fraction_final"]))]
    rows += [
        ("collisions", show(s["collisions"])),
        ("min separation", show(s["min_separation_m"], " m")),
        ("mean speed", show(s["mean_speed_mps"], " m/s") + (f", {s['fast_fraction']:.0%} of robot steps at 0.9 V_max or more" if s["fast_fraction"] is not None else "")),
        ("messages sent", show(s["messages_sent"]) + " (a robot's, per layer and round)"),
        ("bytes sent", show(s["bytes_sent"])),
        ("messages withheld", show(s["messages_withheld"]) + " (robots failing under alpha)"),
        ("deliveries", f"{show(s['deliveries'])} (a message to a robot in range), {show(s['deliveries_dropped'])} more dropped"
         + (f" ({s['deliveries_dropped'] / attempted:.1%})" if (attempted := s["deliveries"] + s["deliveries_dropped"]) else "")),
        ("messages rejected", show(s["messages_rejected"])),
        ("wall time", show(s["wall_time_s"], " s")),
        ("sim speed", show(s["sim_speed"], " sim s / wall s")),
    ]
    if s.get("late_rounds_fraction") is not None:
        rows.append(("late rounds", f"{s['late_rounds_fraction']:.1%}, at most {s['longest_late_s']:.3g} s late;"
                     f" {s['waited_rounds_fraction']:.1%} late after waiting for neighbours in other processes"))
        if s["longest_lead_s"]:
            rows.append(("lead", f"at most {s['longest_lead_s']:.3g} s ahead of a neighbour in another process"))
    if s.get("step_wall_first_ms") is not None:
        rows.append(("wall per step", f"{s['step_wall_first_ms']:.1f} ms over the first {STEP_WINDOW_S:g} s, {s['step_wall_last_ms']:.1f} ms over the last"))
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (ScenarioError, FieldError, CertificateError, TlsEndpointError) as error:
        print(f"gbpswarm: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (TransportError, ClusterError) as error:
        print(f"gbpswarm: {error}", file=sys.stderr)
        return 1
    except HostLost as error:
        print(f"gbpswarm: {error}", file=sys.stderr)
        return EXIT_HOST_LOST
    except (KeyboardInterrupt, RunInterrupted) as error:
        print(f"gbpswarm: {error or 'interrupted'}", file=sys.stderr)
        return EXIT_INTERRUPTED


COMMANDS = {
    "run": run_command,
    "launch": launch_command,
    "join": join_command,
    "experiment": experiment_command,
    "report": report_command,
    "replay": replay_command,
    "export": export_command,
    "watch": watch_command,
    "certs": certs_command,
    "scenarios": scenarios_command,
    "bench": bench_command,
}

if __name__ == "__main__":
    sys.exit(main())
