"""Mutation testing of the code that makes the results' figures, with mutmut.

    pip install -e '.[mutation]'
    python tests/mutation/run.py                 # every target below
    python tests/mutation/run.py metrics codec   # some of them
    python tests/mutation/run.py --list          # the survivors' diffs too

Each target is run in a copy of the checkout of its own (under --work, kept between runs, so
a second run only tests the mutants of functions that changed) against its own unit tests, so a
mutant is judged by the tests written for that code. A survivor either gets a test or, when it
changes no behaviour, a line in equivalent.toml beside this file saying why. The command exits
1 when a target kills less than 90 % of its non-equivalent mutants.

The compiled kernels, which mutmut's trampolines cannot reach (numba compiles the source it is
given), have hand-made mutants: tests/mutation/hand_mutants.py.
"""

from __future__ import annotations

import argparse
import fnmatch
import shutil
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
KILLED_AT_LEAST = 0.9


@dataclass(frozen=True)
class Target:
    """A module's mutants (`patterns`, mutmut's names, fnmatch-style) and the tests that judge them."""

    source: str
    tests: tuple[str, ...]
    patterns: tuple[str, ...]


def _methods(module: str, cls: str, *names: str) -> tuple[str, ...]:
    return tuple(f"{module}.x\u01c1{cls}\u01c1{name}__mutmut_*" for name in names)


TARGETS = {
    "metrics": Target("sim/world/metrics.py", ("tests/test_metrics.py",), ("sim.world.metrics.*",)),
    "goal": Target("swarm/layers/goal.py", ("tests/test_goal.py",), ("swarm.layers.goal.*",)),
    "sharing": Target(
        "swarm/layers/information.py", ("tests/test_sharing.py", "tests/test_information.py"),
        _methods("swarm.layers.information", "InformationLayers", "begin_update", "outgoing", "_first_updates", "_shared_cells", "forget_links"),
    ),
    "baseline": Target("sim/baselines/hybrid_pso.py", ("tests/test_hybrid_pso.py",), ("sim.baselines.hybrid_pso.*",)),
    "codec": Target("transport/codec.py", ("tests/test_transport.py",), ("transport.codec.*",)),
}


def _config(target: Target) -> str:
    listed = lambda values: "[" + ", ".join(f'"{value}"' for value in values) + "]"  # noqa: E731
    return (
        "\n[tool.mutmut]\n"
        f'source_paths = ["swarm", "transport", "sim"]\n'
        f"only_mutate = {listed([target.source])}\n"
        f"pytest_add_cli_args_test_selection = {listed(target.tests)}\n"
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-x"]\n'
        'also_copy = ["tests", "scenarios", "docs", "README.md"]\n'
    )


def _prepare(work: Path, target: Target) -> None:
    """`work` as a copy of the checkout's files (its mutmut state kept) with the target's config."""
    work.mkdir(parents=True, exist_ok=True)
    for entry in ROOT.iterdir():
        if entry.name in (".git", "mutants", "runs", "build") or entry.name.endswith(".egg-info"):
            continue
        destination = work / entry.name
        if destination.is_symlink() or destination.is_file():
            destination.unlink()
        elif destination.is_dir():
            shutil.rmtree(destination)
        if entry.is_symlink():
            destination.symlink_to(entry.readlink())
        elif entry.is_dir():
            shutil.copytree(entry, destination, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(entry, destination)
    pyproject = work / "pyproject.toml"
    pyproject.write_text(pyproject.read_text() + _config(target))


def _statuses(work: Path, target: Target) -> dict[str, str]:
    done = subprocess.run(["mutmut", "results", "--all", "true"], cwd=work, capture_output=True, text=True, check=True)
    statuses = {}
    for line in done.stdout.splitlines():
        name, _, status = line.strip().rpartition(": ")
        if _matches(name, target):
            statuses[name] = status
    return statuses


def _matches(mutant: str, target: Target) -> bool:
    return any(fnmatch.fnmatchcase(mutant, pattern) for pattern in target.patterns)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("targets", nargs="*", help=f"targets to run, of {', '.join(TARGETS)} (default: all)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/gbpswarm-mutation"), help="where the copies live")
    parser.add_argument("--list", action="store_true", help="print each survivor's diff")
    parser.add_argument("--report-only", action="store_true", help="report the last run without running mutmut")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.targets) - set(TARGETS))
    if unknown:
        parser.error(f"no target {', '.join(unknown)}: the targets are {', '.join(TARGETS)}")
    equivalent = tomllib.loads((HERE / "equivalent.toml").read_text())
    failed = False
    rows, stale = [], []
    for name in args.targets or list(TARGETS):
        target, work = TARGETS[name], args.work / name
        if not args.report_only:
            _prepare(work, target)
            subprocess.run(["mutmut", "run", *target.patterns], cwd=work, check=False, stdout=subprocess.DEVNULL)
        statuses = _statuses(work, target)
        # A name whose mutant is not made, or is killed, names code that changed since its reason was written.
        stale += [mutant for mutant in equivalent if _matches(mutant, target) and statuses.get(mutant, "killed") == "killed"]
        survivors = sorted(mutant for mutant, status in statuses.items() if status != "killed" and mutant not in equivalent)
        killed = sum(status == "killed" for status in statuses.values())
        held = sum(mutant in equivalent and status != "killed" for mutant, status in statuses.items())
        share = killed / max(1, len(statuses) - held)
        failed |= share < KILLED_AT_LEAST
        rows.append((name, len(statuses), killed, len(survivors), held, share))
        for mutant in survivors:
            print(f"{name}: {mutant}: {statuses[mutant]}")
            if args.list:
                shown = subprocess.run(["mutmut", "show", mutant], cwd=work, capture_output=True, text=True)
                print(shown.stdout)
    print(f"\n{'target':10} {'mutants':>8} {'killed':>7} {'survived':>9} {'equivalent':>11} {'killed of the rest':>19}")
    for name, made, killed, survived, held, share in rows:
        print(f"{name:10} {made:8d} {killed:7d} {survived:9d} {held:11d} {share:18.1%}")
    if stale:
        print(f"\nequivalent.toml names mutants this run did not make or killed (their code changed): {stale}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
