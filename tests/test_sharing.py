"""The Information layer's sharing rule (`information.shared_cells`, docs/design.md section 2.3,
"Shared cells"): exactly which cells each robot of a link sends the other, update after update.

The world is CellGrid(100, 10): 10 x 10 cells of 10 m, cell = 10 row + column, centre
(5 + 10 column, 5 + 10 row); r_C = 20 m. Robots stand still where they are put and are given
their measurements by hand; each Information update runs as `swarm.engine.do_rounds` runs it:
every robot measures and begins its update where it stands (`begin_step`), then N_I = 5 rounds,
each every robot's message to its neighbours (one batched `outgoing`), then every robot loading
its neighbours' messages and iterating (in the engine the last round's messages are loaded at the
first round of the next step). Updates are T_C^I / dT = 10 steps of 5 rounds apart, so update u
starts at round 50 u; a link that forms when the robots meet at round 50 has its first update
at update 1.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import message_part
from swarm.config import InformationParams, RobotParams
from swarm.engine import robots_of_process
from swarm.layers.information import NAME, PSI, CellGrid, InformationLayers
from swarm.robot import layer_shapes
from swarm.messages import RoundMessages
from transport.codec import LayerMessage
from transport.link import Mailroom, RobotLink
from transport.memory import MemoryHub, MemoryTransport
from transport.radio import Radio

GRID = CellGrid(100.0, 10.0)
COMM_RADIUS_M = 20.0
ROUNDS = 5
UPDATE_ROUNDS = 50
MET = 50  # the round the robots of a link first heard each other: update 1 is the link's first

# Two robots 15 m apart, A (id 0) at (15, 15) and B (id 1) at (30, 15), and the cells each
# knows (measured before they met), with their centres' distances to A and to B:
#   A knows 10 (5, 15): 10 and 25 m, near A only; 12 (25, 15): 10 and 5 m, near both;
#           14 (45, 15): 30 and 15 m, near B only; 88 (85, 85): 99 and 89 m, near neither.
#   B knows 3 (35, 5): 22.4 and 11.2 m, near B only; 20 (5, 25): 14.1 and 26.9 m, near A only;
#           21 (15, 25): 10 and 18.0 m, near both; 77 (75, 75): 84.9 and 75 m, near neither.
# Cell 11 (15, 15), under A and 15 m from B, nobody measured: its messages are zero.
PAIR = np.array([[15.0, 15.0], [30.0, 15.0]])
PAIR_KNOWS = {0: [10, 12, 14, 88], 1: [3, 20, 21, 77]}
PAIR_LINKED = {0: {1: MET}, 1: {0: MET}}

# Three robots in a row, A (0) at (14, 55), B (1) at (30, 55), C (2) at (48, 55): A-B 16 m and
# B-C 18 m are links, A-C (34 m) is not. Row 5 cells (y = 55) and their distances to A, B, C:
#   50 (5, 55): 9, 25, 43;  52 (25, 55): 11, 5, 23;  54 (45, 55): 31, 15, 3;  55 (55, 55): 41, 25, 7.
# So cell 55, C's own (within C's 10 m sensor range), is far from both robots of the link A-B.
CHAIN = np.array([[14.0, 55.0], [30.0, 55.0], [48.0, 55.0]])
CHAIN_LINKED = {0: {1: MET}, 1: {0: MET, 2: MET}, 2: {1: MET}}


def _layers(shared_cells: str, n_robots: int, **params) -> InformationLayers:
    return InformationLayers(GRID, dataclasses.replace(InformationParams(), shared_cells=shared_cells, **params), COMM_RADIUS_M, n_robots)


def _update(layers: InformationLayers, update: int, positions: np.ndarray, links: dict, measured: dict | None = None) -> list[dict]:
    """Information update `update` of every robot, standing at `positions`: each robot measures
    its cells of `measured` (robot: cells, each psi 0.5) and begins its update, then N_I rounds,
    in each of which every robot with neighbours (`links`, robot: {neighbour: round the link
    formed}) sends them its message, all of them computed at once, and every robot loads the
    messages of its neighbours and iterates. Returns each round's messages, by sender."""
    n = len(positions)
    for robot, cells in (measured or {}).items():
        layers.measure(robot, np.array(cells, dtype=np.int64), np.full(len(cells), 0.5))
    for robot in range(n):
        layers.begin_update(robot, positions[robot])
    talking = [robot for robot in range(n) if links.get(robot)]
    recipients = [np.array(sorted(links[robot]), dtype=np.int64) for robot in talking]
    heard = [np.array(sorted(links.get(robot, {})), dtype=np.int64) for robot in range(n)]
    rounds = []
    for round_in_update in range(ROUNDS):
        round_index = update * UPDATE_ROUNDS + round_in_update
        outgoing = layers.outgoing(
            talking, recipients, [positions[to] for to in recipients], [[links[robot][n] for n in to.tolist()] for robot, to in zip(talking, recipients)],
        ) if talking else []
        sent = {
            robot: LayerMessage(robot, NAME, round_index, positions[robot], to, *message)
            for robot, to, message in zip(talking, recipients, outgoing)
        }
        layers.receive(list(range(n)), RoundMessages(list(range(n)), [[sent[other] for other in ids.tolist()] for ids in heard]), heard)
        layers.iterate(np.arange(n))
        rounds.append(sent)
    return rounds


def _cells(rounds: list[dict], sender: int, recipient: int) -> list[list[int]]:
    """The cells `sender` sent `recipient` in each round of an update."""
    return [message_part(sent[sender], recipient).variables.tolist() for sent in rounds]


def _pair(shared_cells: str) -> InformationLayers:
    """A and B of `PAIR`, apart in update 0 (each measuring what it knows), met at round 50."""
    layers = _layers(shared_cells, 2)
    _update(layers, 0, PAIR, {}, PAIR_KNOWS)
    return layers


@pytest.mark.parametrize("rule", ["link", "news"])
def test_link_and_news_rules_swap_whole_maps_in_the_first_update_then_share_the_cells_near_either_robot(rule):
    """"link", and "news" with nothing new: in every round of the link's first update each
    robot sends every cell it has a nonzero message for, near or far: A its four, B its four
    (cell 11, never measured, not at all). From then on, the cells within r_C of A or of B: A 10
    (near A), 12 (both), 14 (near B only: the recipient's cell) and not 88; B 3 (near B), 20 (near
    A only), 21 (both), not 77. What each learnt from the other is never sent back (its message
    is all of the belief). Under "news", A's own cells had psi precision 100 (one measurement,
    s_psi 0.1) at the start of update 1 and still have, so far cell 88 is settled and stays with
    A; what A learnt from B in update 1 is news in update 2 (its precision grew from none) but
    is all of A's belief there, a zero message to B, and is not sent."""
    layers = _pair(rule)
    first = _update(layers, 1, PAIR, PAIR_LINKED)
    assert _cells(first, 0, 1) == [[10, 12, 14, 88]] * ROUNDS
    assert _cells(first, 1, 0) == [[3, 20, 21, 77]] * ROUNDS
    for update in (2, 3):
        later = _update(layers, update, PAIR, PAIR_LINKED)
        assert _cells(later, 0, 1) == [[10, 12, 14]] * ROUNDS, update
        assert _cells(later, 1, 0) == [[3, 20, 21]] * ROUNDS, update


def test_sender_rule_shares_only_the_cells_near_the_sender_from_the_first_update_on():
    """"sender": the cells within r_C of the sender, and no more when robots meet: A sends 10
    and 12, not 14 (near B only) nor 88; B sends 3 and 21, not 20 (near A only) nor 77."""
    layers = _pair("sender")
    for update in (1, 2, 3):
        rounds = _update(layers, update, PAIR, PAIR_LINKED)
        assert _cells(rounds, 0, 1) == [[10, 12]] * ROUNDS, update
        assert _cells(rounds, 1, 0) == [[3, 21]] * ROUNDS, update


def _chain_news(shared_cells: str, **params) -> tuple[InformationLayers, list[list[list[int]]]]:
    """The `CHAIN`, linked from round 50: B measured cell 52 in update 0, C measures the cells
    within its sensor's 10 m, 54 and 55, in every update from 2 on. Returns the layers and, for
    updates 1 to 5, the cells B sent A in each round; B sends C its 52 alone throughout, as what
    it knows of 54 and 55 came from C."""
    layers = _layers(shared_cells, 3, **params)
    _update(layers, 0, CHAIN, {}, {1: [52]})
    to_a = []
    for update in range(1, 6):
        rounds = _update(layers, update, CHAIN, CHAIN_LINKED, {2: [54, 55]} if update >= 2 else {})
        to_a.append(_cells(rounds, 1, 0))
        assert _cells(rounds, 1, 2) == [[52]] * ROUNDS, update
    return layers, to_a


def test_a_far_cell_just_learnt_is_news_for_an_update_or_two_then_stays_local():
    """C measures cell 55 (psi precision 100) at the start of update 2; B learns it in update
    2's first round (precision 100 / (1 + 100) = 0.990, s_c = 1). Cell 55 is 41 m from A and 25
    m from B. B's precision on it at the start of update 1 and of update 2 was 0, so it is news
    in update 2 (from round 1, once B knows it) and all of update 3; at update 4 the start of
    the previous update (3) had 0.990 and B now has 200/201 then 300/301 = 0.997 < 2 x 0.990,
    so it is no longer news, and from then on B sends A what "link" sends: its cell 52 and cell
    54 (15 m from B). Update 1 is the link's first: B's whole map, 52 alone."""
    _, to_a = _chain_news("news")
    with_news = [52, 54, 55]
    assert to_a == [
        [[52]] * ROUNDS,
        [[52]] + [with_news] * (ROUNDS - 1),
        [with_news] * ROUNDS,
        [[52, 54]] * ROUNDS,
        [[52, 54]] * ROUNDS,
    ]


def test_under_the_link_rule_a_far_cell_never_crosses_a_link_far_from_it():
    """The same chain under "link": cell 55, far from A and B, never goes from B to A; 54,
    near B, does from the round B learns it."""
    _, to_a = _chain_news("link")
    assert to_a == [[[52]] * ROUNDS, [[52]] + [[52, 54]] * (ROUNDS - 1)] + [[[52, 54]] * ROUNDS] * 3


def test_news_is_a_psi_precision_more_than_twice_that_at_the_start_of_the_previous_update():
    """With s_c = 1e-3 a consensus message carries nearly all the neighbour's precision
    (lambda / (1 + 1e-6 lambda)), so B's psi precision on C's far cell 55 follows C's: C measures
    it twice in update 2 (200), once in update 4 (300: 1.5 times), six times in update 6 (900: 3
    times). B's precision, at the start of each update / after its first round, and at the start
    of the previous update:
      update 2: 0 / 200, previous 0: news once known (round 1 on);
      update 3: 200, previous 0: news;
      update 4: 200 / 300, previous 200: at most 1.5 times, not news;
      update 5: 300, previous 200: 1.5 times, not news;
      update 6: 300 / 900, previous 300: 3 times from round 1, news;
      update 7: 900, previous 300: news;
      update 8: 900, previous 900: not news."""
    layers = _layers("news", 3, sigma_consensus=1e-3)
    c_measures = {2: [55, 55], 4: [55], 6: [55] * 6}
    sent = []
    for update in range(1, 9):
        rounds = _update(layers, update, CHAIN, CHAIN_LINKED, {2: c_measures[update]} if update in c_measures else {})
        sent.append([55 in cells for cells in _cells(rounds, 1, 0)])
    never, always, from_round_1 = [False] * ROUNDS, [True] * ROUNDS, [False] + [True] * (ROUNDS - 1)
    assert sent == [never, from_round_1, always, never, never, from_round_1, always, never]
    assert _psi_precision(layers, 1, 55) == pytest.approx(900.0 / (1.0 + 1e-6 * 900.0), rel=1e-12)


def test_a_zero_message_is_never_sent_even_in_a_whole_map_swap():
    """"link", the chain's first update, a whole-map swap: A measured cells 10 and 50, B cell 52,
    C nothing. B sends C its 52 and, from round 1 (once it knows them), A's 10 and 50, but A only
    52: what B knows of 10 and 50 came from A, so its message to A there is zero. C, knowing only
    what B told it, sends B nothing at all. Nobody sends a cell nobody measured, such as 51 and
    53 under A and B. In update 2 A sends B only 50 (9 m from A), not 10 (41 m from A, 47.2 m from
    B), and B sends C only 52 (5 m from B), not 50 (25 m from B, 43 m from C)."""
    layers = _layers("link", 3)
    _update(layers, 0, CHAIN, {}, {0: [10, 50], 1: [52]})
    rounds = _update(layers, 1, CHAIN, CHAIN_LINKED)
    assert _cells(rounds, 0, 1) == [[10, 50]] * ROUNDS
    assert _cells(rounds, 1, 0) == [[52]] * ROUNDS
    assert _cells(rounds, 1, 2) == [[52]] + [[10, 50, 52]] * (ROUNDS - 1)
    assert _cells(rounds, 2, 1) == [[]] * ROUNDS
    later = _update(layers, 2, CHAIN, CHAIN_LINKED)
    assert _cells(later, 0, 1) == [[50]] * ROUNDS
    assert _cells(later, 1, 0) == [[52]] * ROUNDS
    assert _cells(later, 1, 2) == [[52]] * ROUNDS
    assert _cells(later, 2, 1) == [[]] * ROUNDS


def test_a_link_that_forms_again_after_a_silence_swaps_whole_maps_again():
    """"link": A and B meet at round 50 (whole maps in update 1, then the cells near either in
    update 2), part in update 3 (no messages), and meet again at round 160, between updates 3
    and 4: the link formed again, and update 4 is its first, so A sends its whole map again,
    10, 12, 14 and 88 (what it learnt from B, still held, stays a zero message to B), and in
    update 5 the cells near either again; B likewise."""
    layers = _pair("link")
    assert _cells(_update(layers, 1, PAIR, PAIR_LINKED), 0, 1) == [[10, 12, 14, 88]] * ROUNDS
    assert _cells(_update(layers, 2, PAIR, PAIR_LINKED), 0, 1) == [[10, 12, 14]] * ROUNDS
    _update(layers, 3, PAIR, {})
    again = {0: {1: 160}, 1: {0: 160}}
    rounds = _update(layers, 4, PAIR, again)
    assert _cells(rounds, 0, 1) == [[10, 12, 14, 88]] * ROUNDS
    assert _cells(rounds, 1, 0) == [[3, 20, 21, 77]] * ROUNDS
    rounds = _update(layers, 5, PAIR, again)
    assert _cells(rounds, 0, 1) == [[10, 12, 14]] * ROUNDS
    assert _cells(rounds, 1, 0) == [[3, 20, 21]] * ROUNDS


def test_a_new_neighbour_gets_the_whole_map_while_an_old_one_gets_the_near_cells():
    """"link": A and B linked since round 50; C, out of their reach until then, stands at (40,
    15), 10 m from B and 25 m from A, and its link with B forms at round 120. In update 3 B's one
    message gives C B's whole map (its 3, 20, 21, 77 and A's 10, 12, 14, 88, learnt in update 1)
    and A only B's own cells near A or B (3, 20, 21). C knows only what B told it and sends
    nothing. In update 4 C gets the cells within r_C of B or of C: 3 (11.2 m from B), 12 (5 m
    from B), 14 (15 m from B, 5 m from C), 21 (18.0 m from B); not 10 (25 m from B, 35 m from
    C), 20 (26.9 and 36.4 m), nor 77 and 88."""
    layers = _layers("link", 3)
    positions = np.vstack([PAIR, [[40.0, 15.0]]])
    _update(layers, 0, positions, {}, PAIR_KNOWS)
    _update(layers, 1, positions, PAIR_LINKED)
    _update(layers, 2, positions, PAIR_LINKED)
    three = {0: {1: MET}, 1: {0: MET, 2: 120}, 2: {1: 120}}
    rounds = _update(layers, 3, positions, three)
    assert _cells(rounds, 1, 2) == [[3, 10, 12, 14, 20, 21, 77, 88]] * ROUNDS
    assert _cells(rounds, 1, 0) == [[3, 20, 21]] * ROUNDS
    assert _cells(rounds, 2, 1) == [[]] * ROUNDS
    later = _update(layers, 4, positions, three)
    assert _cells(later, 1, 2) == [[3, 12, 14, 21]] * ROUNDS
    assert _cells(later, 1, 0) == [[3, 20, 21]] * ROUNDS


def _psi_precision(layers, robot: int, cell: int) -> float:
    """The psi precision of the robot's belief of the cell."""
    return float(layers.beliefs(np.array([robot * layers.grid.n_cells + cell]))[1][0, PSI])


class _StandingBody:
    """A body that senses nothing and stays where it is: the robots' positions are set by hand."""

    def sense(self, step):
        return np.zeros(0, dtype=np.int64), np.zeros(0)

    def move_to(self, state):
        pass


def _heard_from(robot, sender: int, position: np.ndarray, round_index: int) -> None:
    """The robot's round `round_index`, in which it took one message (a plan) of `sender`'s from
    the round before, started as `swarm.engine.do_rounds` starts it."""
    empty = np.zeros(0, dtype=np.int64)
    plan = LayerMessage(sender, "planning", round_index - 1, position, empty, empty, np.zeros((0, 4)), np.zeros((0, 0), dtype=bool),
                        np.zeros((0, 4)), np.zeros((0, 4, 4)))
    robot.start_round(round_index, [plan])


def _robots_a_and_c() -> tuple:
    """Robots A (id 0, Information period 1 s) at A's place of `PAIR` and C (id 2, period 2 s)
    of a process of three, under "link", A knowing `PAIR_KNOWS[0]`; B (id 1) is heard only."""
    params = RobotParams(world_size_m=100.0, cell_m=10.0, radius_m=1.0, max_speed_mps=5.0, comm_radius_m=COMM_RADIUS_M, dt_s=0.1,
                         information=InformationParams(shared_cells="link"))
    mailroom = Mailroom(MemoryTransport(MemoryHub()), "sharing", layer_shapes(params), 3)
    radio = Radio(COMM_RADIUS_M, 0.0, 3, 0)
    starts = np.array([PAIR[0], PAIR[1], [20.0, 25.0]])
    a, _, c = robots_of_process([0, 1, 2], params, starts, [_StandingBody() for _ in range(3)],
                                [RobotLink(mailroom, i, radio) for i in range(3)], 0, [1.0, 1.0, 2.0])
    a.stack.information.measure(a.index, np.array(PAIR_KNOWS[0]), np.full(4, 0.5))
    return a, c


def test_a_link_forms_again_only_after_more_than_an_information_period_of_silence():
    """Robot A, Information period 1 s (10 steps of 5 rounds: 50 rounds), hears B in rounds 1
    to 20 (the link forms at round 1), at 50, at 100 (50 rounds after it last heard B: one
    period, not more, so the same link), at 151 (51 rounds after: the link forms again at 151),
    200 and 250. The engine passes these rounds to the Information layer: in A's updates at
    rounds 50, 100, 200 and 250 its message to B is its whole map (10, 12, 14, 88) at 50 and 200,
    the first updates of the link's two formings, and the cells near either robot (10, 12, 14)
    at 100 and 250. Robot C, period 2 s (100 rounds), keeps its link when it hears B 100 rounds
    after it last did, not 101."""
    a, c = _robots_a_and_c()
    formed, sent = {}, {}
    for round_index in [*range(1, 21), 50, 100, 151, 200, 250]:
        _heard_from(a, 1, PAIR[1], round_index)
        formed[round_index] = a.link_formed[1]
        if round_index % UPDATE_ROUNDS == 0:
            layers, index = a.stack.information, a.index
            layers.begin_update(index, a.position)
            (message,) = layers.outgoing([index], [np.array([1])], [PAIR[1:]], [[a.link_formed[1]]])
            sent[round_index] = message[0].tolist()
    assert formed == {**{r: 1 for r in [*range(1, 21), 50, 100]}, 151: 151, 200: 151, 250: 151}
    assert sent == {50: [10, 12, 14, 88], 100: [10, 12, 14], 200: [10, 12, 14, 88], 250: [10, 12, 14]}
    slow = {}
    for round_index in (1, 101, 202):
        _heard_from(c, 1, PAIR[1], round_index)
        slow[round_index] = c.link_formed[1]
    assert slow == {1: 1, 101: 1, 202: 202}


def test_a_robot_keeps_its_links_of_the_last_gap_only_not_every_neighbour_it_met():
    """Robot A (a link forms again after 50 silent rounds) hears robot 10 at round 1, 11 at 60,
    12 at 120 and 13 at 180, each once, and sends each its map in that round: at each round it
    keeps what it noted of the links heard in the last 50 rounds, not of all four."""
    a, _ = _robots_a_and_c()
    layers, index = a.stack.information, a.index
    kept = {}
    for neighbour, round_index in zip([10, 11, 12, 13], [1, 60, 120, 180]):
        _heard_from(a, neighbour, PAIR[1], round_index)
        layers.begin_update(index, a.position)
        layers.outgoing([index], [np.array([neighbour])], [PAIR[1:]], [[a.link_formed[neighbour]]])
        kept[round_index] = (sorted(a.link_formed), sorted(layers.first_update[index]))
    assert kept == {1: ([10], [10]), 60: ([11], [11]), 120: ([12], [12]), 180: ([13], [13])}


def test_a_psi_precision_exactly_twice_that_at_the_start_of_the_previous_update_is_not_news():
    """"news" is a psi precision MORE than twice that at the start of the previous update. B
    measured its cell 77 (75 m from B, 84.9 m from A) once in update 0: psi precision
    s_psi^-2 = 100, and so at the start of update 1. It measures 77 once more at the start of
    update 2: 100 + 100 = 200, exactly 2 x 100 (A's message back on 77 is zero, all of A's
    belief being B's message, so B's belief is its two measurements alone). So 77 is not news in
    update 2, and B sends A what "link" sends: 3, 20, 21. A measures its cell 88 (89 m from B,
    99 m from A) twice at the start of update 2: 300 > 2 x 100, news, so A sends 10, 12, 14
    and 88 in every round of update 2."""
    layers = _pair("news")
    _update(layers, 1, PAIR, PAIR_LINKED)
    rounds = _update(layers, 2, PAIR, PAIR_LINKED, {0: [88, 88], 1: [77]})
    at_start_of_update_1 = layers.psi_precision_at_starts[0]
    assert at_start_of_update_1[1, 77] == pytest.approx(100.0, rel=1e-12)
    assert _psi_precision(layers, 1, 77) == 2.0 * at_start_of_update_1[1, 77]
    assert _psi_precision(layers, 0, 88) == pytest.approx(3.0 * at_start_of_update_1[0, 88], rel=1e-12)
    assert _cells(rounds, 1, 0) == [[3, 20, 21]] * ROUNDS
    assert _cells(rounds, 0, 1) == [[10, 12, 14, 88]] * ROUNDS


def test_robot_indices_given_as_numpy_32_bit_integers_name_the_same_robots():
    """`outgoing`'s robots are indices into the process's arrays, of whatever integer type (a
    numpy 32-bit integer is what numpy 1.x on Windows makes of a Python int): given as
    np.int32, "link" gives the pair what it gives for Python ints. In the link's first update
    (the link formed at round 50) A sends its whole map, 10, 12, 14, 88, and B its 3, 20, 21,
    77; in the next update, the cells near either robot: A 10, 12, 14 and B 3, 20, 21."""
    layers = _pair("link")
    a, b = np.int32(0), np.int32(1)
    sent = []
    for _ in range(2):
        layers.begin_update(a, PAIR[0])
        layers.begin_update(b, PAIR[1])
        messages = layers.outgoing([a, b], [np.array([1]), np.array([0])], [PAIR[1:], PAIR[:1]], [[MET], [MET]])
        sent.append([message[0].tolist() for message in messages])
    assert sent == [[[10, 12, 14, 88], [3, 20, 21, 77]], [[10, 12, 14], [3, 20, 21]]]


def test_a_robot_forgets_neighbours_it_never_shared_an_update_with():
    """A neighbour heard but never sent an update (it was failing, say) has no link noted: the
    robot lets it go like any other, without complaint."""
    a, _ = _robots_a_and_c()
    layers, index = a.stack.information, a.index
    _heard_from(a, 10, PAIR[1], 1)
    layers.begin_update(index, a.position)
    layers.outgoing([index], [np.array([10])], [PAIR[1:]], [[a.link_formed[10]]])
    layers.forget_links(index, [10, 11])
    assert layers.first_update[index] == {}

