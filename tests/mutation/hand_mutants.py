"""Hand-made mutants of the compiled kernels, which mutmut cannot reach (numba compiles the
source it is given, and mutmut's trampolines are not numba code).

    python tests/mutation/hand_mutants.py            # every mutant
    python tests/mutation/hand_mutants.py -k sign    # those whose name contains "sign"

Each mutant is one plausible slip, an exact edit of one line, made in a copy of the checkout
(under --work) and judged by the tests named beside it; the copy's kernels compile afresh for
each mutant (about 20 s). The command exits 1 when a mutant survives.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
COMPILED = "swarm/gbp/compiled.py"
JIT = "swarm/gbp/jit.py"
INFORMATION_KERNELS = "swarm/layers/information_kernels.py"
PLANNING_KERNELS = "swarm/layers/planning_kernels.py"
GOAL_KERNELS = "swarm/layers/goal_kernels.py"
GBP_TESTS = ("tests/test_gbp.py",)


@dataclass(frozen=True)
class Mutant:
    name: str
    path: str
    line: str
    mutated: str
    tests: tuple[str, ...]


MUTANTS = [
    Mutant("messages_to_owner: the Schur complement's eta sign", COMPILED,
           "                total -= lam_f[row, i, d + k] * b[k, d]", "                total += lam_f[row, i, d + k] * b[k, d]",
           GBP_TESTS + ("tests/test_goal.py",)),
    Mutant("messages_to_owner: the neighbour's side left out", COMPILED,
           "                a[i, j] = lam_f[row, d + i, d + j] + remote_lam[row, i, j]", "                a[i, j] = lam_f[row, d + i, d + j]",
           GBP_TESTS + ("tests/test_goal.py",)),
    Mutant("pair_messages: the row's last message not taken out", COMPILED,
           "                out_eta[out] -= row_eta[row]", "                out_eta[out] -= 0.0 * row_eta[row]",
           GBP_TESTS + ("tests/test_goal.py",)),
    Mutant("distance_potentials: h's sign", COMPILED,
           "        target -= 1.0 - distance / threshold", "        target += 1.0 - distance / threshold",
           ("tests/test_factors.py", "tests/test_goal.py")),
    Mutant("distance_potentials: active at the threshold itself", COMPILED,
           "        if not (distance < threshold and distance > 0.0):", "        if not (distance < 1.1 * threshold and distance > 0.0):",
           ("tests/test_factors.py", "tests/test_goal.py")),
    Mutant("replace_rows: a row coming again loses its message", COMPILED,
           "            msg_eta[out] = old_msg_eta[look]", "            msg_eta[out] = 0.0",
           GBP_TESTS + ("tests/test_goal.py",)),
    Mutant("scatter_add: assigns instead of adding", COMPILED,
           "        target[index[row]] += values[row]", "        target[index[row]] = values[row]",
           GBP_TESTS),
    Mutant("chain_messages: the Schur complement's eta sign", COMPILED,
           "                        total -= cross[row, i, k] * b[k, d]", "                        total += cross[row, i, k] * b[k, d]",
           GBP_TESTS),
    Mutant("chain_beliefs: the message of the factor after a state left out", PLANNING_KERNELS,
           "                eta[robot, state] += msg_eta[robot, state, 0]", "                eta[robot, state] += 0.0 * msg_eta[robot, state, 0]",
           GBP_TESTS),
    Mutant("linearised_potentials: the residual's sign", COMPILED,
           "            target[j] = total + residual[row, j]", "            target[j] = total - residual[row, j]",
           ("tests/test_factors.py",)),
    Mutant("solve_in_place: back substitution's sign", JIT,
           "                total -= a[row, k] * b[k, j]", "                total += a[row, k] * b[k, j]",
           GBP_TESTS),
    Mutant("remaining_beliefs: the row's message not taken out", INFORMATION_KERNELS,
           "                        e = e - row_eta[at, k]", "                        e = e",
           ("tests/test_information.py", "tests/test_sharing.py")),
    Mutant("remaining_beliefs: a message that is all of a belief still sent", INFORMATION_KERNELS,
           "                    if remaining <= rounding * precision:", "                    if remaining < 0.0:",
           ("tests/test_information.py", "tests/test_sharing.py")),
    Mutant("delivered_rows: a member that is not taking still given rows", COMPILED,
           "        if not taking[place]:", "        if False:",
           ("tests/test_swarm.py",)),
    Mutant("remaining_beliefs: a held row passed over", INFORMATION_KERNELS,
           "        if at == end or keys[at] >= key:", "        if at == end or keys[at] > key:",
           ("tests/test_information.py", "tests/test_sharing.py")),
    Mutant("with_news: a psi precision exactly twice the earlier one counted as news", INFORMATION_KERNELS,
           "        if is_named or prior[cell] + sensor[robot, cell] + consensus[robot, cell] > growth * precision_before[robot, cell]:",
           "        if is_named or prior[cell] + sensor[robot, cell] + consensus[robot, cell] >= growth * precision_before[robot, cell]:",
           ("tests/test_sharing.py",)),
    Mutant("consensus_update: s_c^2 left out of the message's precision", INFORMATION_KERNELS,
           "            new_lam[k] = (own * other - cross * cross + own * remote_lam[i, k]) * inverse",
           "            new_lam[k] = (own * other - cross * cross + own * remote_lam[i, k]) / remote_lam[i, k]",
           ("tests/test_information.py", "tests/test_gbp.py")),
    Mutant("consensus_update: the old message not taken out of the sum", INFORMATION_KERNELS,
           "            sum_lam[target, k] += new_lam[k] - msg_lam[row, k]", "            sum_lam[target, k] += new_lam[k]",
           ("tests/test_information.py",)),
    Mutant("refresh_means: the sensor sum left out of the precision", INFORMATION_KERNELS,
           "            p = prior_lam[cell, k] + sensor_lam[v, k] + sum_lam[v, k]", "            p = prior_lam[cell, k] + sum_lam[v, k]",
           ("tests/test_information.py",)),
    Mutant("insert_rows: an added row after the held one", COMPILED,
           "        stop = before[i]", "        stop = min(before[i] + 1, n)",
           ("tests/test_information.py", "tests/test_gbp.py")),
    Mutant("goal_targets: the last of equally low cells", GOAL_KERNELS,
           "            if value < best:", "            if value <= best:",
           ("tests/test_goal.py",)),
    Mutant("goal_targets: a kept target kept once visited", GOAL_KERNELS,
           "        if keep_target and held != -1 and not mean[r, held, zeta] > 0.0:", "        if keep_target and held != -1:",
           ("tests/test_goal.py",)),
    Mutant("goal_targets: the farthest unvisited cell", GOAL_KERNELS,
           "                nearest = min(nearest, dx * dx + dy * dy)", "                nearest = max(nearest if nearest < np.inf else 0.0, dx * dx + dy * dy)",
           ("tests/test_goal.py",)),
    Mutant("goal_targets: equally near cells not equal", GOAL_KERNELS,
           "                if dx * dx + dy * dy <= nearest + equally_near:", "                if dx * dx + dy * dy <= nearest:",
           ("tests/test_goal.py",)),
    Mutant("codec check: a repeated variable passes", "transport/codec.py",
           "        if value <= previous:\n            faults |= _VARIABLES_FAULT", "        if value < previous:\n            faults |= _VARIABLES_FAULT",
           ("tests/test_transport.py",)),
    Mutant("codec check: a negative precision passes", "transport/codec.py",
           "        elif value < 0.0 and index % row_size % step == 0:", "        elif value < -1.0 and index % row_size % step == 0:",
           ("tests/test_transport.py",)),
    Mutant("codec check: a non-finite eta passes", "transport/codec.py",
           "    for value in eta.flat:\n        if not math.isfinite(value):", "    for value in eta.flat:\n        if False:",
           ("tests/test_transport.py",)),
    Mutant("let_go_dormant: a row heard in the last update not kept as live", INFORMATION_KERNELS,
           "            if heard[row] >= live_from[owner] or kept < limit:", "            if heard[row] > live_from[owner] or kept < limit:",
           ("tests/test_information.py",)),
    Mutant("let_go_dormant: the least precise rows kept", INFORMATION_KERNELS,
           "                    if precision[other] > precision[row] or (precision[other] == precision[row] and (",
           "                    if precision[other] < precision[row] or (precision[other] == precision[row] and (",
           ("tests/test_information.py",)),
    Mutant("let_go_dormant: a row let go leaves its message in the sum", INFORMATION_KERNELS,
           "                sum_eta[target, k] -= msg_eta[r, k]", "                sum_eta[target, k] -= 0.0",
           ("tests/test_information.py",)),
    Mutant("let_go_dormant: the cell's count of rows not lowered", INFORMATION_KERNELS,
           "            held[target] -= 1", "            held[target] -= 0",
           ("tests/test_information.py",)),
]


def _copy(work: Path) -> None:
    if work.exists():
        shutil.rmtree(work)
    shutil.copytree(ROOT, work, symlinks=True, ignore=shutil.ignore_patterns(".git", "mutants", "runs", "build", "*.egg-info", "__pycache__"))


def _run(work: Path, mutant: Mutant) -> tuple[bool, float]:
    """Whether the mutant's tests fail with it in place (killed), and how long they took."""
    source = work / mutant.path
    text = (ROOT / mutant.path).read_text()
    if text.count(mutant.line) != 1:
        raise SystemExit(f"{mutant.name}: its line is not once in {mutant.path} (the code changed): {mutant.line!r}")
    source.write_text(text.replace(mutant.line, mutant.mutated))
    started = time.perf_counter()
    try:
        done = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *mutant.tests],
            cwd=work, capture_output=True, text=True,
        )
    finally:
        source.write_text(text)
    return done.returncode != 0, time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-k", default="", help="run only the mutants whose name contains this")
    parser.add_argument("--work", type=Path, default=Path("/tmp/gbpswarm-hand-mutants"), help="the copy's folder")
    args = parser.parse_args(argv)
    chosen = [mutant for mutant in MUTANTS if args.k in mutant.name]
    _copy(args.work)
    survived = []
    for mutant in chosen:
        killed, seconds = _run(args.work, mutant)
        print(f"{'killed  ' if killed else 'SURVIVED'} {seconds:6.1f} s  {mutant.name}", flush=True)
        if not killed:
            survived.append(mutant.name)
    print(f"\n{len(chosen)} mutants, {len(chosen) - len(survived)} killed, {len(survived)} survived")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
