"""The Information layer's consensus: cells that come and go from what a neighbour shares, no
prior on cells nobody measured, and what robots that meet share."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from swarm.config import InformationParams
from conftest import factor_to_variable, lone_information_layer, message_part
from swarm.layers.information import DIM, NAME, PSI, ZETA, CellGrid, ConsensusRows, InformationLayers, visited
from swarm.gbp.graph import KEY_BITS, row_key, split_key
from swarm.messages import RoundMessages
from transport.codec import LayerMessage


# Most tests here put each robot alone in its process (`lone_information_layer`): its own
# `InformationLayers`, in which it is robot ALONE, whatever its id.
ALONE = 0


def _psi(layers: InformationLayers, robot: int = ALONE) -> np.ndarray:
    """The robot's psi beliefs, (cells,)."""
    return layers.mean[robot, :, PSI]


def _zeta(layers: InformationLayers, robot: int = ALONE) -> np.ndarray:
    """The robot's zeta beliefs, (cells,)."""
    return layers.mean[robot, :, ZETA]


def _lam(layers: InformationLayers, robot: int = ALONE) -> np.ndarray:
    """The diagonals of the robot's belief precisions, (cells, 2)."""
    return layers.beliefs(robot * layers.grid.n_cells + np.arange(layers.grid.n_cells))[1]


def _iterate(processes: list[InformationLayers]) -> None:
    """One GBP iteration of each lone robot's layer, process after process."""
    for layers in processes:
        layers.iterate(np.array([ALONE]))


def _message(layers: InformationLayers, sender: int, recipients, position=(15.0, 15.0)) -> LayerMessage:
    """The lone robot's (id `sender`) message to `recipients`, all standing at `position`, their
    links formed at round 0."""
    recipients = np.atleast_1d(np.asarray(recipients, dtype=np.int64))
    positions = np.tile(np.asarray(position, dtype=float), (len(recipients), 1))
    (outgoing,) = layers.outgoing([ALONE], [recipients], [positions], [[0] * len(recipients)])
    return LayerMessage(sender, NAME, 0, np.asarray(position, dtype=float), recipients, *outgoing)


def _exchange(a: InformationLayers, b: InformationLayers, rounds: int) -> None:
    """Rounds in which lone robots 0 (`a`) and 1 (`b`) swap messages and iterate."""
    for _ in range(rounds):
        to_b, to_a = _message(a, 0, 1), _message(b, 1, 0)
        a.receive([ALONE], RoundMessages([0], [[to_a]]), [np.array([1])])
        b.receive([ALONE], RoundMessages([1], [[to_b]]), [np.array([0])])
        _iterate([a, b])


def _robot_1_learnt_cell_0(keep_dormant: bool) -> tuple[InformationLayers, InformationLayers]:
    """Two robots in range, each alone in its process; robot 0 measured cell 0 and robot 1
    learnt it by consensus."""
    params = dataclasses.replace(InformationParams(), keep_dormant=keep_dormant, shared_cells="sender")
    a, b = (lone_information_layer(CellGrid(30.0, 10.0), params, comm_radius_m=50.0) for _ in range(2))
    a.measure(ALONE, np.array([0]), np.array([0.3]))
    a.begin_update(ALONE, np.array([15.0, 15.0]))
    b.begin_update(ALONE, np.array([15.0, 15.0]))
    _exchange(a, b, 10)
    return a, b


def _assert_away(b: InformationLayers, learnt: float, shown: float, keep_dormant: bool) -> None:
    """While robot 0 does not send cell 0: kept dormant, robot 1 keeps what it learnt of it;
    deleted, it knows nothing of it any more, and its belief shows the last mean it had."""
    assert _lam(b)[0, PSI] == (pytest.approx(learnt, rel=1e-9) if keep_dormant else 0.0)
    assert _psi(b)[0] == pytest.approx(shown, abs=1e-12)


@pytest.mark.parametrize("keep_dormant", [True, False])
def test_a_cell_leaving_and_rejoining_the_active_set_is_not_counted_twice(keep_dormant):
    """Robot 1 learns cell 0 from robot 0, which measured it. Cell 0 then leaves what robot 0
    shares and comes back, five times. Kept dormant, robot 1 keeps what it learnt while the cell
    is away; deleted, as the reference does, it forgets it and learns it anew. Either way its
    precision on psi there is what one exchange gave: never the same information twice."""
    a, b = _robot_1_learnt_cell_0(keep_dormant)
    learnt, shown = _lam(b)[0, PSI], _psi(b)[0]
    for _ in range(5):
        a.begin_update(ALONE, np.array([44.0, 44.0]))  # every cell's centre within r_C but cell 0's
        _exchange(a, b, 3)
        _assert_away(b, learnt, shown, keep_dormant)
        a.begin_update(ALONE, np.array([15.0, 15.0]))
        _exchange(a, b, 3)
    assert _lam(b)[0, PSI] == pytest.approx(learnt, rel=1e-9)


@pytest.mark.parametrize("keep_dormant", [True, False])
def test_a_neighbour_silent_for_a_round_is_not_counted_twice(keep_dormant):
    """A round in which every message of robot 0 is lost (a drop, or out of range for a while):
    kept dormant, robot 1's factors keep robot 0's last message; deleted, what came through
    them goes with them until robot 0 is heard again. Either way, after five such rounds what
    it learnt is counted once."""
    a, b = _robot_1_learnt_cell_0(keep_dormant)
    learnt, shown = _lam(b)[0, PSI], _psi(b)[0]
    for _ in range(5):
        b.receive([ALONE], RoundMessages([1], [[]]), [np.zeros(0, dtype=np.int64)])
        _iterate([b])
        _assert_away(b, learnt, shown, keep_dormant)
        _exchange(a, b, 3)
    assert _lam(b)[0, PSI] == pytest.approx(learnt, rel=1e-9)


def _all_in_range(n_robots: int, prior_precision: float) -> list[InformationLayers]:
    """The layers of `n_robots` robots (id = place in the list), each alone in its process."""
    params = dataclasses.replace(InformationParams(), sigma_psi=0.01, prior_precision=prior_precision)
    layers = [lone_information_layer(CellGrid(100.0, 10.0), params, comm_radius_m=100.0) for _ in range(n_robots)]
    for layer in layers:
        layer.begin_update(ALONE, np.array([50.0, 50.0]))
    return layers


def _exchange_all(layers: list[InformationLayers], rounds: int) -> None:
    ids = np.arange(len(layers))
    for _ in range(rounds):
        sent = [_message(layer, i, ids[ids != i], position=(50.0, 50.0)) for i, layer in enumerate(layers)]
        for i, layer in enumerate(layers):
            layer.receive([ALONE], RoundMessages([i], [[m for m in sent if m.sender != i]]), [ids[ids != i]])
        _iterate(layers)


@pytest.mark.parametrize("n_robots", [3, 10, 20])
def test_what_one_robot_measured_reaches_every_robot_in_range_within_an_update(n_robots):
    """N robots all in range of each other for two updates; then robot 0 measures the source
    cell (psi 0). With no prior on unmeasured cells, within one update (N_I = 5 exchanges)
    every other robot believes the measured value, far below the source threshold psi* = 10/255."""
    layers = _all_in_range(n_robots, prior_precision=0.0)
    _exchange_all(layers, 10)
    layers[0].measure(ALONE, np.array([12]), np.array([0.0]))
    _exchange_all(layers, 5)
    for layer in layers[1:]:
        assert abs(_psi(layer)[12]) < 1e-9 and visited(_zeta(layer))[12]
        assert not visited(_zeta(layer))[np.arange(100) != 12].any(), "a cell nobody measured became known"
        np.testing.assert_array_equal(_psi(layer)[np.arange(100) != 12], 1.0)


def test_a_weak_prior_is_echoed_until_it_outvotes_a_measurement():
    """The same with the earlier weak prior (std 100) among 20 robots: the prior, passed around
    the loops of the consensus graph, makes every robot sure that an unmeasured cell is 1, and
    the one measurement cannot pull the others' beliefs below psi*: the test above would fail."""
    layers = _all_in_range(20, prior_precision=1e-4)
    _exchange_all(layers, 10)
    layers[0].measure(ALONE, np.array([12]), np.array([0.0]))
    _exchange_all(layers, 5)
    assert min(_psi(layer)[12] for layer in layers[1:]) > 10 / 255
    assert min(_lam(layer)[40, PSI] for layer in layers[1:]) > 10.0, "an unmeasured cell's prior was not echoed"


def test_no_prior_keeps_unmeasured_cells_exactly_uninformed_and_unsent():
    """A cell nobody measured has zero precision in every belief, however long robots talk, and
    is never sent: only what a robot knows travels."""
    a, b = _all_in_range(2, prior_precision=0.0)
    a.measure(ALONE, np.array([3, 4]), np.array([0.2, 0.6]))
    _exchange_all([a, b], 10)
    unmeasured = np.ones(100, dtype=bool)
    unmeasured[[3, 4]] = False
    assert not _lam(a)[unmeasured].any() and not _lam(b)[unmeasured].any()
    assert _message(a, 0, [1]).variables.tolist() == [3, 4]
    assert _message(b, 1, [0]).variables.size == 0, "robot 1 knows only what robot 0 told it"
    np.testing.assert_allclose(_psi(b)[[3, 4]], _psi(a)[[3, 4]], atol=1e-12)


def _chain(shared_cells: str, updates: int) -> tuple[list[InformationLayers], list[LayerMessage]]:
    """Four robots in a row 30 m apart with r_C 35: each hears only the next; robot 0 measures
    cell 0 (centre (5, 5)), 41 m from robot 1 and further from the others, in the second update,
    after each link's first update (the swap on meeting) is done. Each robot is alone in its
    process. Returns the layers and the last messages sent."""
    params = dataclasses.replace(InformationParams(), sigma_psi=0.01, shared_cells=shared_cells)
    layers = [lone_information_layer(CellGrid(200.0, 10.0), params, comm_radius_m=35.0) for _ in range(4)]
    positions = np.array([[15.0 + 30.0 * i, 15.0] for i in range(4)])
    for update in range(updates):
        if update == 1:
            layers[0].measure(ALONE, np.array([0]), np.array([0.0]))
        for layer, position in zip(layers, positions):
            layer.begin_update(ALONE, position)
        for _ in range(5):
            sent = []
            for i, layer in enumerate(layers):
                recipients = np.array([j for j in (i - 1, i + 1) if 0 <= j < 4], dtype=np.int64)
                (outgoing,) = layer.outgoing([ALONE], [recipients], [positions[recipients]], [[0] * len(recipients)])
                sent.append(LayerMessage(i, NAME, 0, positions[i], recipients, *outgoing))
            for i, layer in enumerate(layers):
                neighbours = np.array([j for j in (i - 1, i + 1) if 0 <= j < 4], dtype=np.int64)
                layer.receive([ALONE], RoundMessages([i], [[sent[j] for j in neighbours.tolist()]]), [neighbours])
            _iterate(layers)
    return layers, sent


@pytest.mark.parametrize("shared_cells", ["link", "news"])
def test_news_crosses_a_chain_of_links_within_an_update(shared_cells):
    """With the "link" rule a cell far from a link's two robots does not cross it: only robot 0's
    neighbour learns what robot 0 measured. As news, the measurement crosses the whole chain
    (three links) within the update; two updates later it is no longer news, and robot 1 stops
    sending it to robot 2, as with the "link" rule."""
    layers, _ = _chain(shared_cells, updates=2)
    learnt = [bool(visited(_zeta(layer))[0]) and abs(_psi(layer)[0]) < 1e-6 for layer in layers]
    assert learnt == ([True, True, True, True] if shared_cells == "news" else [True, True, False, False])
    _, sent = _chain(shared_cells, updates=4)
    assert 0 not in message_part(sent[1], 2).variables.tolist()


def test_consensus_rows_are_every_pair_ever_sent_sorted_round_after_round():
    """Rows of several owners after many rounds of neighbours sending random cells: every
    (owner, neighbour, cell) ever sent, sorted; a held row keeps its message to the owner's
    cell; a new row starts from a zero message, in the recent level; the remote sides pending
    are those that came since their owner's last take, the newest for each row, and a take
    gives exactly its owners' pending sides, in key order, each found in its level."""
    rng = np.random.default_rng(11)
    rows = ConsensusRows()
    ever: set[int] = set()
    pending: dict[int, np.ndarray] = {}
    for round_index in range(30):
        came = []
        for owner in range(3):
            for sender in np.sort(rng.choice(8, size=rng.integers(0, 4), replace=False)).tolist():
                came += [(owner, sender, cell) for cell in np.sort(rng.choice(60, size=rng.integers(1, 12), replace=False)).tolist()]
        key = row_key(*np.array(came, dtype=np.int64).reshape(-1, 3).T)
        remote_eta = rng.normal(size=(len(key), DIM))
        before = {int(k): m.copy() for k, m in zip(rows.key, rows.msg_eta)}
        rows.take_remote(key, remote_eta, np.ones((len(key), DIM)))
        assert rows.recent.key.tolist() == sorted(set(key.tolist()) - before.keys())
        ever |= set(key.tolist())
        pending.update({int(k): row for k, row in zip(key, remote_eta)})
        assert rows.pending_key.tolist() == sorted(pending)
        np.testing.assert_array_equal(rows.pending_eta, [pending[k] for k in rows.pending_key.tolist()])
        taking = np.flatnonzero(rng.random(3) < 0.4)
        taken_key, in_recent, at, taken_eta, _ = rows.take_pending(taking)
        expected = sorted(k for k in pending if k >> (2 * KEY_BITS) in taking.tolist())
        assert taken_key.tolist() == expected
        assert [(rows.recent if recent else rows.main).key[row] for recent, row in zip(in_recent, at)] == expected
        np.testing.assert_array_equal(taken_eta, np.reshape([pending.pop(k) for k in expected], (-1, DIM)))
        assert rows.key.tolist() == sorted(ever), f"round {round_index}: rows are not every key ever sent, sorted"
        owner, neighbour, cell = split_key(rows.key)
        assert (owner.tolist(), neighbour.tolist(), cell.tolist()) == (rows.owner.tolist(), rows.neighbour.tolist(), rows.cell.tolist())
        for k, message in zip(rows.key.tolist(), rows.msg_eta):
            if k in before:
                np.testing.assert_array_equal(message, before[k])
            else:
                assert not message.any()
        rows.merged().msg_eta[:] = rng.normal(size=rows.msg_eta.shape)


def test_every_pending_side_taken_at_once_is_found_in_its_level_as_the_levels_merge():
    """Taking every owner's pending sides (the usual round) gives each its row in its level, in
    rounds whose new rows merge the levels as they come and in rounds that only add to the
    recent one; a take with nothing pending gives nothing."""
    rng = np.random.default_rng(12)
    rows = ConsensusRows()
    rows.RECENT_ROWS = 16
    merged_rounds = 0
    for _ in range(40):
        came = sorted({(owner, sender, cell) for owner in range(3) for sender in rng.choice(6, size=2, replace=False).tolist()
                       for cell in rng.choice(40, size=rng.integers(1, 6), replace=False).tolist()})
        key = row_key(*np.array(came, dtype=np.int64).T)
        main_rows = len(rows.main)
        rows.take_remote(key, rng.normal(size=(len(key), DIM)), np.ones((len(key), DIM)))
        merged_rounds += len(rows.main) != main_rows
        taken_key, in_recent, at, _, _ = rows.take_pending(None)
        assert taken_key.tolist() == key.tolist()
        assert [(rows.recent if recent else rows.main).key[row] for recent, row in zip(in_recent, at)] == key.tolist()
        assert all(len(taken) == 0 for taken in rows.take_pending(None)), "nothing is pending once taken"
    assert 5 <= merged_rounds <= 35


def _messages_for(round_index: int, robot_id: int, n_cells: int) -> list[LayerMessage]:
    """Random Information messages to `robot_id` from some of robots 11, 12 and 13, the same for
    a given round and recipient wherever it is hosted."""
    rng = np.random.default_rng([round_index, robot_id])
    messages = []
    for sender in (11, 12, 13):
        if rng.random() < 0.3:
            continue
        cells = np.sort(rng.choice(n_cells, size=rng.integers(1, n_cells), replace=False))
        carried = np.ones((1, len(cells)), dtype=bool)
        messages.append(LayerMessage(sender, NAME, round_index, np.zeros(2), np.array([robot_id]), cells, np.zeros((0, DIM)), carried,
                                     rng.normal(size=(len(cells), DIM)), rng.uniform(0.0, 2.0, size=(len(cells), DIM))))
    return messages


def test_beliefs_kept_as_running_sums_are_the_sums_of_the_rows_and_each_robots_own():
    """After many rounds of random messages, each robot's consensus sum is the sum of its rows'
    messages (to rounding), each row's message is the one a computation from its remote side
    gives (updating only the fresh rows misses none), and a robot's beliefs are bit for bit
    those it has alone in a process, whichever robots share its arrays and whichever level of
    rows holds its rows."""
    params = dataclasses.replace(InformationParams(), sigma_psi=0.01)
    grid = CellGrid(60.0, 10.0)
    together = InformationLayers(grid, params, 50.0, 3)
    alone = InformationLayers(grid, params, 50.0, 1)
    heard = np.array([11, 12, 13])
    for round_index in range(40):
        if round_index % 7 == 0:
            cells = np.array([round_index % grid.n_cells, 5])
            together.measure(1, cells, np.array([0.2, 0.7]))
            alone.measure(0, cells, np.array([0.2, 0.7]))
        together.receive([0, 1, 2], RoundMessages([0, 1, 2], [_messages_for(round_index, i, grid.n_cells) for i in range(3)]), [heard] * 3)
        alone.receive([0], RoundMessages([1], [_messages_for(round_index, 1, grid.n_cells)]), [heard])
        if round_index % 3 != 2:  # now and then two receives before an iteration
            together.iterate(np.array([0, 1, 2]))
            alone.iterate(np.array([0]))
        if round_index in (11, 25):  # rows held in other levels than the lone robot's
            together.rows.merged()
    for name in ("mean", "sensor_eta", "sensor_lam", "sum_eta", "sum_lam"):
        np.testing.assert_array_equal(getattr(together, name)[1], getattr(alone, name)[0], err_msg=name)
    together.iterate(np.array([0, 1, 2]))
    rows = together.rows
    assert not len(rows.pending_key)
    expected_eta, expected_lam = np.zeros_like(together.sum_eta), np.zeros_like(together.sum_lam)
    np.add.at(expected_eta, (rows.owner, rows.cell), rows.msg_eta)
    np.add.at(expected_lam, (rows.owner, rows.cell), rows.msg_lam)
    np.testing.assert_allclose(together.sum_eta, expected_eta, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(together.sum_lam, expected_lam, rtol=1e-12, atol=1e-12)
    last_remote = {}
    for round_index in range(40):
        for robot in range(3):
            for message in _messages_for(round_index, robot, grid.n_cells):
                for cell, eta, lam in zip(message.variables.tolist(), message.eta, message.lam):
                    last_remote[int(row_key(robot, message.sender, cell))] = (eta, lam)
    assert rows.key.tolist() == sorted(last_remote)
    n = len(rows)
    eta_f, lam_f = together.consensus.potential(np.zeros((n, 2 * DIM)))
    eta_in, lam_in = np.zeros((n, 2, DIM)), np.zeros((n, 2, DIM, DIM))
    eta_in[:, 1] = [last_remote[k][0] for k in rows.key.tolist()]
    lam_in[:, 1, range(DIM), range(DIM)] = [last_remote[k][1] for k in rows.key.tolist()]
    lam_in[:, 0] = np.eye(DIM)
    full_eta, full_lam = factor_to_variable(eta_f, lam_f, eta_in, lam_in, targets=(0,))
    np.testing.assert_allclose(rows.msg_eta, full_eta[:, 0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rows.msg_lam, full_lam[:, 0][:, range(DIM), range(DIM)], rtol=1e-12, atol=1e-12)


def test_outgoing_sends_each_recipient_its_shared_cells_belief_less_its_rows_message():
    """Robots of one process with rows from random messages, each sending to several
    recipients (some with rows, some without): every recipient's part carries exactly the cells
    within r_C of the sender whose belief less the row's last message (the whole belief where
    there is no row) is not zero, with those numbers, and the message's variables are the union
    of its parts' cells; the rows are in both levels."""
    params = dataclasses.replace(InformationParams(), sigma_psi=0.01, shared_cells="sender")
    grid = CellGrid(60.0, 10.0)
    layers = InformationLayers(grid, params, 25.0, 3)
    heard = np.array([11, 12, 13])
    for round_index in range(6):
        layers.measure(round_index % 3, np.array([round_index, 7, 20 + round_index]), np.array([0.2, 0.7, 0.4]))
        layers.receive([0, 1, 2], RoundMessages([0, 1, 2], [_messages_for(round_index, i, grid.n_cells) for i in range(3)]), [heard] * 3)
        layers.iterate(np.array([0, 1, 2]))
        if round_index == 2:
            layers.rows.merged()
    assert len(layers.rows.main) and len(layers.rows.recent)
    starts = np.array([[5.0, 5.0], [30.0, 30.0], [55.0, 20.0]])
    for robot, start in enumerate(starts):
        layers.begin_update(robot, start)
    recipients = [np.array([11, 12, 40]), np.array([13]), np.array([11, 12, 13, 14])]
    positions = [np.zeros((len(to), 2)) for to in recipients]
    sent = layers.outgoing([0, 1, 2], recipients, positions, [[0] * len(to) for to in recipients])
    rows = dict(zip(layers.rows.key.tolist(), zip(layers.rows.msg_eta, layers.rows.msg_lam)))
    for robot, to, (variables, _, carried, eta, lam) in zip(range(3), recipients, sent):
        message = LayerMessage(robot, NAME, 0, starts[robot], to, variables, np.zeros((0, DIM)), carried, eta, lam)
        every_cell = set()
        for recipient in to.tolist():
            expected_cells, expected_eta, expected_lam = [], [], []
            for cell in grid.cells_within(starts[robot], 25.0).tolist():
                (belief_eta,), (belief_lam,) = layers.beliefs(np.array([robot * grid.n_cells + cell]))
                held = rows.get(int(row_key(robot, recipient, cell)))
                if held is not None:
                    remaining_lam = belief_lam - held[1]
                    rounding = remaining_lam <= 1e-9 * belief_lam
                    belief_eta = np.where(rounding, 0.0, belief_eta - held[0])
                    belief_lam = np.where(rounding, 0.0, remaining_lam)
                if belief_eta.any() or belief_lam.any():
                    expected_cells.append(cell)
                    expected_eta.append(belief_eta)
                    expected_lam.append(belief_lam)
            part = message_part(message, recipient)
            assert part.variables.tolist() == expected_cells, (robot, recipient)
            np.testing.assert_array_equal(part.eta, np.reshape(expected_eta, (-1, DIM)))
            np.testing.assert_array_equal(part.lam, np.reshape(expected_lam, (-1, DIM)))
            every_cell |= set(expected_cells)
        assert variables.tolist() == sorted(every_cell)
    assert any(len(part) for part in (sent[0][3], sent[2][3]))


def test_two_robots_beliefs_equal_the_exact_solution_of_their_joint_graph():
    """Two robots in range, each having measured some cells (one cell both, one twice), with a
    weak prior: after their exchanges, through the layers' own receive, iterate and outgoing,
    each cell's belief means equal the exact solution of the joint graph (priors, sensor
    factors, one consensus factor per cell), which for two robots is a tree."""
    params = dataclasses.replace(InformationParams(), prior_precision=0.01, shared_cells="link")
    layers = InformationLayers(CellGrid(30.0, 10.0), params, 100.0, 2)
    measured = {0: (np.array([0, 1, 4, 4]), np.array([0.1, 0.5, 0.3, 0.35])), 1: (np.array([4, 6, 8]), np.array([0.6, 0.2, 0.9]))}
    for robot, (cells, values) in measured.items():
        layers.measure(robot, cells, values)
        layers.begin_update(robot, np.array([15.0, 15.0]))
    position = np.array([[15.0, 15.0]])
    for _ in range(6):
        sent = [LayerMessage(robot, NAME, 0, position[0], np.array([1 - robot]),
                             *layers.outgoing([robot], [np.array([1 - robot])], [position], [[0]])[0]) for robot in (0, 1)]
        layers.receive([0, 1], RoundMessages([0, 1], [[sent[1]], [sent[0]]]), [np.array([1]), np.array([0])])
        layers.iterate(np.array([0, 1]))
    prior_eta, prior_lam = params.prior_precision * layers.uninformed, np.full((9, DIM), params.prior_precision)
    own = [(prior_eta + layers.sensor_eta[robot], prior_lam + layers.sensor_lam[robot]) for robot in (0, 1)]
    s = params.sigma_consensus**-2
    (eta_a, lam_a), (eta_b, lam_b) = own
    # Per cell and component: [[lam_a + s, -s], [-s, lam_b + s]] x = [eta_a, eta_b].
    determinant = (lam_a + s) * (lam_b + s) - s * s
    exact_a = ((lam_b + s) * eta_a + s * eta_b) / determinant
    exact_b = (s * eta_a + (lam_a + s) * eta_b) / determinant
    np.testing.assert_allclose(layers.mean[0], exact_a, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(layers.mean[1], exact_b, rtol=1e-10, atol=1e-12)


def test_what_a_robot_knows_only_from_a_neighbour_is_never_sent_back_to_it():
    """Robot 1 knows only what robot 0 told it, so its messages to robot 0 are flat and carry
    no cells, however much robot 0's messages change from round to round (their precisions
    jump across six orders of magnitude here): taking a row's message out of a belief kept as
    a running sum leaves rounding, not information, and rounding never travels (nor fails the
    codec's check as a negative precision)."""
    rng = np.random.default_rng(8)
    params = dataclasses.replace(InformationParams(), shared_cells="link")
    b = lone_information_layer(CellGrid(60.0, 10.0), params, comm_radius_m=100.0)
    b.begin_update(ALONE, np.array([30.0, 30.0]))
    cells = np.arange(36)
    for round_index in range(50):
        lam = 10.0 ** rng.uniform(-3.0, 3.0, size=(36, DIM))
        told = LayerMessage(0, NAME, round_index, np.array([30.0, 30.0]), np.array([1]), cells, np.zeros((0, DIM)),
                            np.ones((1, 36), dtype=bool), lam * rng.uniform(-1.0, 1.0, size=(36, DIM)), lam)
        b.receive([ALONE], RoundMessages([1], [[told]]), [np.array([0])])
        _iterate([b])
        assert _message(b, 1, 0).variables.size == 0, f"round {round_index}: robot 1 sent robot 0 its own news back"


@pytest.mark.parametrize("world_m, radius_m", [(30.0, 30.0), (100.0, 10.0), (200.0, 7.3), (200.0, 50.0), (500.0, 50.0), (100.0, 100.0)])
def test_the_cells_near_a_point_are_every_cell_whose_centre_is_within_the_radius(world_m, radius_m):
    """`CellGrid.near_pairs` measures only a window of cells around each point: it must find
    every cell the distance to every centre finds, in point then cell order, for points inside,
    on the edge of and outside the world, and on cell centres and corners; a point that is not
    finite has none."""
    grid = CellGrid(world_m, 10.0)
    rng = np.random.default_rng(3)
    points = np.vstack([
        rng.uniform(-15.0, world_m + 15.0, (200, 2)), [[0.0, 0.0], [world_m, world_m], [10.0, 20.0]], grid.centres()[:40],
        [[np.nan, np.nan]],
    ])
    delta = grid.centres()[None, :, :] - points[:, None, :]
    distance = np.hypot(delta[..., 0], delta[..., 1])
    every_centre = distance <= radius_m
    point, cell = grid.near_pairs(points, radius_m)
    order = point * grid.n_cells + cell
    assert np.all(order[1:] > order[:-1])
    near = np.zeros(every_centre.shape, dtype=bool)
    near[point, cell] = True
    close_call = np.abs(distance - radius_m) < 1e-9
    assert np.array_equal(near[~close_call], every_centre[~close_call])
    assert near.any()


def _links_schedule(n_updates: int, seed: int) -> list[list[tuple[int, np.ndarray]]]:
    """For each update, the neighbours (of 11 to 17) heard and the cells each sends."""
    rng = np.random.default_rng(seed)
    return [
        [(sender, np.sort(rng.choice(6, size=rng.integers(1, 6), replace=False)))
         for sender in np.sort(rng.choice(np.arange(11, 18), size=rng.integers(0, 5), replace=False)).tolist()]
        for _ in range(n_updates)
    ]


def _links_message(update: int, sender: int, cells: np.ndarray) -> LayerMessage:
    rng = np.random.default_rng([update, sender])
    return LayerMessage(sender, NAME, update, np.zeros(2), np.array([0]), cells, np.zeros((0, DIM)), np.ones((1, len(cells)), dtype=bool),
                        rng.normal(size=(len(cells), DIM)), rng.uniform(0.1, 2.0, size=(len(cells), DIM)))


@pytest.mark.parametrize("links_per_cell", [1, 2, 3])
def test_a_cell_keeps_the_rows_heard_lately_and_the_most_precise_up_to_its_limit(links_per_cell):
    """A robot hears neighbours 11 to 17 send random cells over 40 updates of two rounds. Where
    a new row makes a cell's rows more than `links_per_cell`, the rows heard in this update or
    the last all stay, then those whose message is the most precise on psi (equal ones: the
    most recently heard, then by neighbour id) up to the limit, and the rest go; a neighbour
    let go that sends the cell again comes back as a new row. The rows held, their count per
    cell and the beliefs are those of that rule worked out row by row here, each kept row's
    message the one its last remote side gives."""
    params = dataclasses.replace(InformationParams(), links_per_cell=links_per_cell)
    grid = CellGrid(30.0, 10.0)
    layers = InformationLayers(grid, params, 50.0, 1)
    heard_at: dict[tuple[int, int], int] = {}
    remote: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    eta_f, lam_f = layers.consensus.uniform_potential

    def message_precision(row) -> float:
        """The row's message's psi precision, from its last remote side (the factor's Schur complement)."""
        own, cross, other = lam_f[0, PSI, PSI], lam_f[0, PSI, DIM + PSI], lam_f[0, DIM + PSI, DIM + PSI]
        incoming = remote[row][1][PSI]
        return own - cross * cross / (other + incoming)

    let_go = 0
    for update, senders in enumerate(_links_schedule(40, seed=links_per_cell), start=1):
        layers.begin_update(0, np.array([15.0, 15.0]))
        for _ in range(2):
            messages = [_links_message(update, sender, cells) for sender, cells in senders]
            layers.receive([0], RoundMessages([0], [messages]), [np.array([sender for sender, _ in senders], dtype=np.int64)])
            layers.iterate(np.array([0]))
            new_cells = set()
            for message in messages:
                for cell, eta, lam in zip(message.variables.tolist(), message.eta, message.lam):
                    row = (message.sender, cell)
                    if row not in heard_at:
                        new_cells.add(cell)
                    heard_at[row], remote[row] = update, (eta, lam)
            for cell in new_cells:
                rows = sorted((row for row in heard_at if row[1] == cell), key=lambda row: (-message_precision(row), -heard_at[row], row[0]))
                if len(rows) > links_per_cell:
                    for index, row in enumerate(rows):
                        if heard_at[row] < update - 1 and index >= links_per_cell:
                            del heard_at[row], remote[row]
                            let_go += 1
        kept = sorted(row_key(0, sender, cell) for sender, cell in heard_at)
        assert layers.rows.key[layers.rows.heard >= 0].tolist() == kept, f"update {update}"
        held = np.bincount([cell for _, cell in heard_at], minlength=grid.n_cells)
        np.testing.assert_array_equal(layers.rows_held[0], held)
    assert let_go > 10, "the schedule lets rows go"
    rows = sorted(heard_at)
    eta_f, lam_f = layers.consensus.potential(np.zeros((len(rows), 2 * DIM)))
    eta_in, lam_in = np.zeros((len(rows), 2, DIM)), np.zeros((len(rows), 2, DIM, DIM))
    eta_in[:, 1] = [remote[row][0] for row in rows]
    lam_in[:, 1, range(DIM), range(DIM)] = [remote[row][1] for row in rows]
    lam_in[:, 0] = np.eye(DIM)
    message_eta, message_lam = factor_to_variable(eta_f, lam_f, eta_in, lam_in, targets=(0,))
    expected_eta, expected_lam = np.zeros((grid.n_cells, DIM)), np.zeros((grid.n_cells, DIM))
    np.add.at(expected_eta, [cell for _, cell in rows], message_eta[:, 0])
    np.add.at(expected_lam, [cell for _, cell in rows], message_lam[:, 0][:, range(DIM), range(DIM)])
    eta, lam = layers.beliefs(np.arange(grid.n_cells))
    np.testing.assert_allclose(eta, expected_eta, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(lam, expected_lam, rtol=1e-9, atol=1e-9)


def test_rows_let_go_leave_a_robots_beliefs_those_it_has_alone_in_a_process():
    """With rows let go (links_per_cell 1) and the rows let go dropped from the table as merges
    come, at times that depend on every robot of the process, a robot's beliefs are bit for bit
    those it has alone."""
    params = dataclasses.replace(InformationParams(), sigma_psi=0.01, links_per_cell=1)
    grid = CellGrid(60.0, 10.0)
    together = InformationLayers(grid, params, 50.0, 3)
    alone = InformationLayers(grid, params, 50.0, 1)
    together.rows.RECENT_ROWS = alone.rows.RECENT_ROWS = 8
    heard = np.array([11, 12, 13])
    for round_index in range(60):
        if round_index % 5 == 0:
            for layers, robots in ((together, [0, 1, 2]), (alone, [0])):
                for robot in robots:
                    layers.begin_update(robot, np.array([30.0, 30.0]))
        together.receive([0, 1, 2], RoundMessages([0, 1, 2], [_messages_for(round_index, i, grid.n_cells) for i in range(3)]), [heard] * 3)
        alone.receive([0], RoundMessages([1], [_messages_for(round_index, 1, grid.n_cells)]), [heard])
        together.iterate(np.array([0, 1, 2]))
        alone.iterate(np.array([0]))
    assert together.rows.let_go < len(together.rows) and np.count_nonzero(together.rows_held > 1) > 0
    for name in ("mean", "sensor_eta", "sensor_lam", "sum_eta", "sum_lam", "rows_held"):
        np.testing.assert_array_equal(getattr(together, name)[1], getattr(alone, name)[0], err_msg=name)
