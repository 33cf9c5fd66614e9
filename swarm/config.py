"""Parameters of one robot's factor-graph stack (the paper's defaults, docs/design.md section 2).

These dataclasses are also the `[information]`, `[goal]`, `[planning]` and `[gbp]` sections of a
scenario file, so a parameter is declared once. `field(metadata=...)` carries the allowed range
that scenario validation enforces and the help text that error messages quote.
"""

from __future__ import annotations

from dataclasses import dataclass, field


def param(default, help: str, minimum=None, maximum=None, exclusive_minimum=False, choices=None):
    """A dataclass field with its allowed range, read by the scenario validator."""
    return field(
        default=default,
        metadata={
            "help": help,
            "minimum": minimum,
            "maximum": maximum,
            "exclusive_minimum": exclusive_minimum,
            "choices": choices,
        },
    )


# The rules of which cells a robot shares with a neighbour (InformationParams.shared_cells).
SHARED_CELLS = ("link", "sender", "news")


@dataclass(frozen=True)
class InformationParams:
    """Information layer I: one variable [psi, zeta] per cell (the paper's [p_x, p_y, psi, zeta] less the
    position, which every factor pins to the cell's centre)."""

    period_s: float = param(1.0, "seconds between updates of the layer (T_C^I); measurements too", 0.0, exclusive_minimum=True)
    sigma_psi: float = param(0.1, "sensor noise std of psi (0.01 source seeking, 0.1 exploration)", 0.0, exclusive_minimum=True)
    sigma_zeta: float = param(1e-5, "sensor factor std on the visited flag zeta", 0.0, exclusive_minimum=True)
    sigma_consensus: float = param(1.0, "consensus factor std between robots (s_c)", 0.0, exclusive_minimum=True)
    prior_precision: float = param(
        0.0,
        "precision (1 / std^2) of the prior on every cell's [psi, zeta] about [1, 0]; 0: no prior,"
        " as the reference: a cell nobody measured carries no information and its belief shows [1, 0]."
        " Any positive prior is echoed around the loops of the consensus graph until robots are sure of cells"
        " nobody measured (1e-4 is std 100)",
        0.0,
    )
    shared_cells: str = param(
        "news",
        "which cells a robot shares with a neighbour: \"news\" is \"link\" and, on every link, the cells whose psi"
        " precision has more than doubled since the start of the previous update, so what one robot measures crosses"
        " every chain of links within an update or two; \"link\" (the reference) swaps whole maps in a link's first"
        " update, then shares the cells within r_C of either robot of the link; \"sender\" (the paper's text alone)"
        " shares the cells within r_C of the sender, and nothing more when robots meet",
        choices=SHARED_CELLS,
    )
    keep_dormant: bool = param(
        True,
        "never delete a consensus factor: while its cell is outside the neighbour's active set or the neighbour is"
        " silent (out of range, failing, messages lost) it lies dormant with its last message; false deletes it"
        " with what came through it, as the reference does (a cell known only through it keeps showing its last"
        " mean, carrying no information), and makes it anew when the neighbour sends the cell again",
    )
    links_per_cell: int = param(
        2,
        "most consensus factors a robot keeps for a cell besides those of neighbours heard on it in this update or"
        " the last: where a new one makes more, those least precise on psi go, with what came through them, so memory"
        " stays a few rows a cell however many neighbours a robot meets",
        1,
    )


@dataclass(frozen=True)
class GoalParams:
    """Goal layer G: one 2-D goal variable per robot."""

    period_s: float = param(1.0, "seconds between updates of the layer (T_C^G): goal-diversity exchanges with the neighbours", 0.0, exclusive_minimum=True)
    retarget_period_s: float = param(
        0.1,
        "seconds between recomputing the signal and exploration targets from the Information beliefs and where the"
        " robot is, as the reference does every step: a target learnt visited through consensus is dropped at once,"
        " not a Goal period later (the paper's literal reading: with the layer's update, period_s)",
        0.0,
        exclusive_minimum=True,
    )
    sigma_signal: float = param(1000.0, "signal factor std s_i (0.5 source seeking, 1000 exploration)", 0.0, exclusive_minimum=True)
    sigma_exploration: float = param(0.1, "exploration factor std s_e", 0.0, exclusive_minimum=True)
    sigma_diversity: float = param(0.01, "goal-diversity factor std s_g", 0.0, exclusive_minimum=True)
    sigma_prior: float = param(100.0, "std of the weak prior on the goal", 0.0, exclusive_minimum=True)
    arrival_m: float = param(5.0, "distance at which a random goal counts as reached and is redrawn", 0.0, exclusive_minimum=True)
    keep_target: bool = param(
        True,
        "keep the exploration target until it is visited; false re-picks the nearest unvisited cell at every"
        " update, as the paper reads literally, and a robot halfway between two such cells can dither between them for good",
    )


@dataclass(frozen=True)
class PlanningParams:
    """Planning layer P (gbpplanner): states [x, y, vx, vy] over the horizon.

    safety_factor and sigma_collision depart from the paper's 2.2 and 0.01: with T_H = 1 s the
    dynamics factors (precision about 1e6 on the near states) outweigh a collision factor, so
    robots meeting head-on at V_max slide into r_s, and robots whose goals jump across each
    other's paths (exploration targets change under consensus) slide further; a wider r_s and
    a sharper collision factor keep them apart (README: where gbpswarm departs from the literal reading)."""

    horizon_s: float = param(1.0, "planning horizon T_H in seconds", 0.0, exclusive_minimum=True)
    lookahead_multiple: int = param(3, "states per spacing section of the horizon (gbpplanner)", 1)
    sigma_dynamics: float = param(0.1, "dynamics factor std s_d", 0.0, exclusive_minimum=True)
    sigma_collision: float = param(0.005, "inter-robot collision factor std s_r (the paper: 0.01)", 0.0, exclusive_minimum=True)
    sigma_horizon: float = param(0.1, "std of the horizon state's position prior", 0.0, exclusive_minimum=True)
    sigma_fixed: float = param(1e-6, "std of the 'very strong' priors (current state, horizon velocity)", 0.0, exclusive_minimum=True)
    safety_factor: float = param(2.5, "collision factor distance r_s in robot radii (the paper: 2.2)", 2.0)
    hold_rounds: int = param(
        50,
        "rounds a robot not heard from (its messages lost or late) stays known: it is still sent this robot's plan, and"
        " its collision factors keep its last plan, moved on in time, before they are deleted; 0 forgets it at once"
        " (50 rounds are 1 s at 5 GBP iterations per 0.1 s step)",
        0,
    )


@dataclass(frozen=True)
class GBPParams:
    """How GBP is iterated."""

    iterations: int = param(5, "GBP iterations per layer update (N_I); each exchanges messages with the neighbours", 1)


@dataclass(frozen=True)
class RobotParams:
    """What one robot knows of itself, its world and its radio (assembled by the simulation)."""

    world_size_m: float
    cell_m: float
    radius_m: float
    max_speed_mps: float
    comm_radius_m: float
    dt_s: float
    information: InformationParams = InformationParams()
    goal: GoalParams = GoalParams()
    planning: PlanningParams = PlanningParams()
    gbp: GBPParams = GBPParams()
