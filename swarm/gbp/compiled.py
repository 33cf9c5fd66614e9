"""Compiled GBP kernels (numba): the Planning layer's chains of small dense systems, the
Information layer's consensus rows (their messages, the means they make, what goes to each
neighbour), the rows a round's messages bring, the rows shared with neighbours (their
messages, the potentials they are linearised to, and their merge when a round's messages
come), which rows to let go, and scatter-adds into per-variable sums.

A Planning iteration solves, for every robot, two 4 x 4 systems per dynamics factor and one per
state; an Information iteration is a few elementwise operations per row, over rows scattered
through a large table. As numpy calls, the overhead of each call, or of the gathers and masks
between them, outweighs the arithmetic. Here each kernel is one loop over every robot or row
of a process. Each has explicit signatures (arrays of
any layout), so importing this module compiles every kernel, or loads it from numba's cache on
disk (`cache=True`): a host imports it before its first round, and nothing compiles mid-run,
whatever arrays a caller passes. The layers reach this module through `kernels.compiled()`, so
that commands that run no robot do not pay numba's import.

Division by zero follows numpy (`error_model="numpy"`): a singular system gives non-finite
numbers, which the callers zero or count, as the numpy kernels do.
"""

from __future__ import annotations

import numpy as np
from numba import njit as numba_njit, types

from .graph import KEY_BITS


def _arrays(dtype, *dimensions: int, writable: bool = False) -> list:
    """Arrays of any layout; read-only unless `writable` (writable arrays convert to read-only
    ones, so inputs take either)."""
    return [types.Array(dtype, ndim, "A", readonly=not writable) for ndim in dimensions]


_FLOAT, _INT, _BOOL = types.float64, types.int64, types.boolean


def njit(*signatures, **options):
    """numba's njit, releasing the GIL while a kernel runs: Zenoh's threads, which need it to hand
    a message over, keep reading the process's links (a link that cannot deliver for
    `wait_before_close` is closed, and its messages lost)."""
    return numba_njit(*signatures, nogil=True, **options)


@njit(cache=True, error_model="numpy")
def _solve_in_place(a: np.ndarray, b: np.ndarray) -> None:
    """Solve a x = b for x in place of b, a (n, n) and b (n, m), by Gaussian elimination with
    partial pivoting (a is overwritten)."""
    n, m = a.shape[0], b.shape[1]
    for column in range(n):
        pivot = column
        largest = abs(a[column, column])
        for row in range(column + 1, n):
            if abs(a[row, column]) > largest:
                largest = abs(a[row, column])
                pivot = row
        if pivot != column:
            for j in range(n):
                a[column, j], a[pivot, j] = a[pivot, j], a[column, j]
            for j in range(m):
                b[column, j], b[pivot, j] = b[pivot, j], b[column, j]
        inverse = 1.0 / a[column, column]
        for row in range(column + 1, n):
            factor = a[row, column] * inverse
            if factor != 0.0:
                for j in range(column + 1, n):
                    a[row, j] -= factor * a[column, j]
                for j in range(m):
                    b[row, j] -= factor * b[column, j]
    for row in range(n - 1, -1, -1):
        inverse = 1.0 / a[row, row]
        for j in range(m):
            total = b[row, j]
            for k in range(row + 1, n):
                total -= a[row, k] * b[k, j]
            b[row, j] = total * inverse


@njit(
    types.void(
        *_arrays(_INT, 1), *_arrays(_FLOAT, 3, 4), *_arrays(_FLOAT, 4, 5, writable=True), *_arrays(_FLOAT, 2, 3, 2, 3, 3),
        *_arrays(_INT, 1, writable=True),
    ),
    cache=True, error_model="numpy",
)
def chain_messages(
    robots: np.ndarray, eta: np.ndarray, lam: np.ndarray, msg_eta: np.ndarray, msg_lam: np.ndarray,
    own_eta: np.ndarray, own_lam: np.ndarray, other_eta: np.ndarray, other_lam: np.ndarray, cross: np.ndarray,
    non_finite: np.ndarray,
) -> None:
    """New messages of every dynamics factor of the `robots` (factor f joins states f and f + 1),
    in place of their last ones, `msg_eta` (R, F, 2, d) and `msg_lam` (R, F, 2, d, d), from the
    beliefs `eta` (R, K, d) and `lam` (R, K, d, d). The potential comes as `PairwisePotential`
    lays it out (row t * F + f for the message to slot t of factor f). A message that is not
    finite becomes a zero message and is counted in `non_finite[robot]`."""
    n_factors, d = msg_eta.shape[1], msg_eta.shape[3]
    a = np.empty((d, d))
    b = np.empty((d, d + 1))
    new_eta = np.empty((2, d))
    new_lam = np.empty((2, d, d))
    for robot in robots:
        for f in range(n_factors):
            for target in range(2):
                other = 1 - target
                row = target * n_factors + f
                state = f + other
                for i in range(d):
                    for j in range(d):
                        a[i, j] = other_lam[row, i, j] + (lam[robot, state, i, j] - msg_lam[robot, f, other, i, j])
                        b[i, j] = cross[row, j, i]
                    b[i, d] = other_eta[row, i] + (eta[robot, state, i] - msg_eta[robot, f, other, i])
                _solve_in_place(a, b)
                finite = True
                for i in range(d):
                    total = own_eta[row, i]
                    for k in range(d):
                        total -= cross[row, i, k] * b[k, d]
                    new_eta[target, i] = total
                    finite &= np.isfinite(total)
                    for j in range(d):
                        total = own_lam[row, i, j]
                        for k in range(d):
                            total -= cross[row, i, k] * b[k, j]
                        new_lam[target, i, j] = total
                        finite &= np.isfinite(total)
                if not finite:
                    new_eta[target] = 0.0
                    new_lam[target] = 0.0
                    non_finite[robot] += 1
            msg_eta[robot, f] = new_eta
            msg_lam[robot, f] = new_lam


@njit(
    types.void(
        *_arrays(_INT, 1), *_arrays(_FLOAT, 3, 4, 4, 5), *_arrays(_INT, 1, 1), *_arrays(_FLOAT, 2, 3),
        *_arrays(_FLOAT, 3, 4, 3, writable=True),
    ),
    cache=True, error_model="numpy",
)
def chain_beliefs(
    robots: np.ndarray, prior_eta: np.ndarray, prior_lam: np.ndarray, msg_eta: np.ndarray, msg_lam: np.ndarray,
    row_robot: np.ndarray, row_state: np.ndarray, row_eta: np.ndarray, row_lam: np.ndarray,
    eta: np.ndarray, lam: np.ndarray, mean: np.ndarray,
) -> None:
    """The beliefs of the `robots`' states, in place in `eta`, `lam` and `mean`: each state's
    prior, then the message of the dynamics factor before it, then that of the one after it,
    then the messages of the collision rows (robot `row_robot`, state `row_state`, rows of the
    `robots` only) in row order; each mean solves lam mean = eta."""
    n_states, d = eta.shape[1], eta.shape[2]
    for robot in robots:
        for state in range(n_states):
            eta[robot, state] = prior_eta[robot, state]
            lam[robot, state] = prior_lam[robot, state]
            if state > 0:
                eta[robot, state] += msg_eta[robot, state - 1, 1]
                lam[robot, state] += msg_lam[robot, state - 1, 1]
            if state < n_states - 1:
                eta[robot, state] += msg_eta[robot, state, 0]
                lam[robot, state] += msg_lam[robot, state, 0]
    for row in range(row_robot.shape[0]):
        eta[row_robot[row], row_state[row]] += row_eta[row]
        lam[row_robot[row], row_state[row]] += row_lam[row]
    a = np.empty((d, d))
    b = np.empty((d, 1))
    for robot in robots:
        for state in range(n_states):
            a[:, :] = lam[robot, state]
            b[:, 0] = eta[robot, state]
            _solve_in_place(a, b)
            mean[robot, state] = b[:, 0]


@njit(types.void(*_arrays(_FLOAT, 3, 3, 2, 2), *_arrays(_FLOAT, 2, 3, writable=True)), cache=True, error_model="numpy")
def linearised_potentials(
    jacobian: np.ndarray, precision: np.ndarray, x0: np.ndarray, residual: np.ndarray, eta: np.ndarray, lam: np.ndarray,
) -> None:
    """The potentials of factors linearised at x0, in place in `eta` (n, D) and `lam` (n, D, D):
    eta = J^T L (J x0 + residual), lam = J^T L J, from each row's jacobian J (n, m, D),
    precision L (n, m, m), x0 (n, D) and residual z - h(x0) (n, m)."""
    n, m, size = jacobian.shape
    jt_lambda = np.empty((size, m))
    target = np.empty(m)
    for row in range(n):
        for i in range(size):
            for j in range(m):
                total = 0.0
                for k in range(m):
                    total += jacobian[row, k, i] * precision[row, k, j]
                jt_lambda[i, j] = total
        for j in range(m):
            total = 0.0
            for k in range(size):
                total += jacobian[row, j, k] * x0[row, k]
            target[j] = total + residual[row, j]
        for i in range(size):
            total = 0.0
            for j in range(m):
                total += jt_lambda[i, j] * target[j]
            eta[row, i] = total
            for j in range(size):
                total = 0.0
                for k in range(m):
                    total += jt_lambda[i, k] * jacobian[row, k, j]
                lam[row, i, j] = total


@njit(types.void(*_arrays(_FLOAT, 2), _INT, _FLOAT, _FLOAT, *_arrays(_FLOAT, 2, 3, writable=True)), cache=True, error_model="numpy")
def distance_potentials(x0: np.ndarray, dim: int, threshold: float, sigma: float, eta: np.ndarray, lam: np.ndarray) -> None:
    """The potentials of distance factors (`factors.DistanceFactor`) linearised at the joint
    states x0 (n, 2 dim), in place in `eta` (n, 2 dim) and `lam` (n, 2 dim, 2 dim): with
    J = dh/dx, which is non-zero on the two positions only, eta = J^T L (J x0 - h(x0)) and
    lam = J^T L J, L = 1 / sigma^2; zero for a pair at or beyond `threshold`, where h and J
    are zero, and for two points at one place, where J is."""
    size = 2 * dim
    jacobian = np.empty(size)
    precision = 1.0 / (sigma * sigma)
    for row in range(x0.shape[0]):
        eta[row] = 0.0
        lam[row] = 0.0
        dx = x0[row, 0] - x0[row, dim]
        dy = x0[row, 1] - x0[row, dim + 1]
        distance = np.sqrt(dx * dx + dy * dy)
        if not (distance < threshold and distance > 0.0):
            continue
        scale = -1.0 / (threshold * distance)
        jacobian[:] = 0.0
        jacobian[0], jacobian[1] = scale * dx, scale * dy
        jacobian[dim], jacobian[dim + 1] = -scale * dx, -scale * dy
        target = 0.0
        for k in range(size):
            target += jacobian[k] * x0[row, k]
        target -= 1.0 - distance / threshold
        for i in range(size):
            weighted = jacobian[i] * precision
            eta[row, i] = weighted * target
            for j in range(size):
                lam[row, i, j] = weighted * jacobian[j]


@njit(types.void(*_arrays(_FLOAT, 2, 3, 2, 3), *_arrays(_FLOAT, 2, 3, writable=True), *_arrays(_BOOL, 1, writable=True)), cache=True, error_model="numpy")
def messages_to_owner(
    eta_f: np.ndarray, lam_f: np.ndarray, remote_eta: np.ndarray, remote_lam: np.ndarray, msg_eta: np.ndarray, msg_lam: np.ndarray,
    bad: np.ndarray,
) -> None:
    """The message of each row of pairwise factors (slot 0 the owner's variable, slot 1 the
    neighbour's copy, both of dimension d) to its owner's variable, in place in `msg_eta` (m, d)
    and `msg_lam` (m, d, d): the potential `eta_f` (m, 2d), `lam_f` (m, 2d, 2d), with the
    neighbour's side `remote_eta`, `remote_lam` added to slot 1, marginalised onto slot 0 by
    Schur complement. The owner's own side does not enter a message to its own variable. A row
    whose potential is zero (an inactive factor) gets a zero message without a solve; a message
    that is not finite becomes zero and is marked in `bad`."""
    d = msg_eta.shape[1]
    a = np.empty((d, d))
    b = np.empty((d, d + 1))
    for row in range(msg_eta.shape[0]):
        msg_eta[row] = 0.0
        msg_lam[row] = 0.0
        bad[row] = False
        flat = True
        for i in range(2 * d):
            for j in range(2 * d):
                flat &= lam_f[row, i, j] == 0.0
        if flat:
            continue
        for i in range(d):
            for j in range(d):
                a[i, j] = lam_f[row, d + i, d + j] + remote_lam[row, i, j]
                b[i, j] = lam_f[row, j, d + i]
            b[i, d] = eta_f[row, d + i] + remote_eta[row, i]
        _solve_in_place(a, b)
        finite = True
        for i in range(d):
            total = eta_f[row, i]
            for k in range(d):
                total -= lam_f[row, i, d + k] * b[k, d]
            msg_eta[row, i] = total
            finite &= np.isfinite(total)
            for j in range(d):
                total = lam_f[row, i, j]
                for k in range(d):
                    total -= lam_f[row, i, d + k] * b[k, j]
                msg_lam[row, i, j] = total
                finite &= np.isfinite(total)
        if not finite:
            msg_eta[row] = 0.0
            msg_lam[row] = 0.0
            bad[row] = True


@njit(
    types.void(
        *_arrays(_INT, 1, 1), *_arrays(_FLOAT, 3, 4), *_arrays(_INT, 1), *_arrays(_FLOAT, 2, 3), _INT,
        *_arrays(_FLOAT, 2, 3, writable=True),
    ),
    cache=True,
)
def pair_messages(
    owner: np.ndarray, pair_key: np.ndarray, eta: np.ndarray, lam: np.ndarray, row_key: np.ndarray, row_eta: np.ndarray,
    row_lam: np.ndarray, first: int, out_eta: np.ndarray, out_lam: np.ndarray,
) -> None:
    """What each (owner, recipient) pair sends of a layer whose rows are inter-robot factors
    (Planning's collision rows, Goal's diversity rows), in place in `out_eta` (pairs * n, d) and
    `out_lam` (pairs * n, d, d), pair after pair: every variable from `first` on (n of them) of
    the owner's beliefs `eta` (R, K, d), `lam` (R, K, d, d), less the message of the pair's row
    for the variable, if held (`row_key` sorted; a pair's row for variable v has the key
    `pair_key` + v). A pair's rows are one run of the table, walked with its variables."""
    n = eta.shape[1] - first
    n_rows = row_key.shape[0]
    for p in range(owner.shape[0]):
        o = owner[p]
        base = pair_key[p]
        row = np.searchsorted(row_key, base + first)
        for variable in range(first, eta.shape[1]):
            out = p * n + variable - first
            out_eta[out] = eta[o, variable]
            out_lam[out] = lam[o, variable]
            key = base + variable
            while row < n_rows and row_key[row] < key:
                row += 1
            if row < n_rows and row_key[row] == key:
                out_eta[out] -= row_eta[row]
                out_lam[out] -= row_lam[row]


@njit(
    types.void(
        *_arrays(_BOOL, 1), *_arrays(_INT, 1), *_arrays(_FLOAT, 2, 3, 2, 3, 2), *_arrays(_INT, 1, 1), *_arrays(_FLOAT, 2, 3, 2),
        *_arrays(_INT, 1, writable=True), *_arrays(_FLOAT, 2, 3, 2, 3, 2, writable=True),
    ),
    cache=True,
)
def replace_rows(
    kept: np.ndarray, old_key: np.ndarray, old_msg_eta: np.ndarray, old_msg_lam: np.ndarray, old_remote_eta: np.ndarray,
    old_remote_lam: np.ndarray, old_remote_mean: np.ndarray, new_key: np.ndarray, order: np.ndarray, new_eta: np.ndarray,
    new_lam: np.ndarray, new_mean: np.ndarray, key: np.ndarray, msg_eta: np.ndarray, msg_lam: np.ndarray,
    remote_eta: np.ndarray, remote_lam: np.ndarray, remote_mean: np.ndarray,
) -> None:
    """An inter-robot table's rows after a round (`graph.InterRobotRows.replace`), in place in
    `key` and the message and remote-side arrays: the old rows marked `kept` (sorted by
    `old_key`) and the new rows (`new_key`, none of them kept; `order` sorts them) merged in key
    order, each new row with its remote side and the message to the owner of the old row with
    its key, if there was one, else zero. Numbers are only copied."""
    n_old, n_new = old_key.shape[0], new_key.shape[0]
    old = 0
    while old < n_old and not kept[old]:
        old += 1
    look = 0
    new = 0
    for out in range(key.shape[0]):
        if new == n_new or (old < n_old and old_key[old] <= new_key[order[new]]):
            key[out] = old_key[old]
            msg_eta[out] = old_msg_eta[old]
            msg_lam[out] = old_msg_lam[old]
            remote_eta[out] = old_remote_eta[old]
            remote_lam[out] = old_remote_lam[old]
            remote_mean[out] = old_remote_mean[old]
            old += 1
            while old < n_old and not kept[old]:
                old += 1
            continue
        row = order[new]
        new += 1
        key[out] = new_key[row]
        remote_eta[out] = new_eta[row]
        remote_lam[out] = new_lam[row]
        remote_mean[out] = new_mean[row]
        while look < n_old and old_key[look] < new_key[row]:
            look += 1
        if look < n_old and old_key[look] == new_key[row]:
            msg_eta[out] = old_msg_eta[look]
            msg_lam[out] = old_msg_lam[look]
        else:
            msg_eta[out] = 0.0
            msg_lam[out] = 0.0


@njit([types.void(*_arrays(_FLOAT, ndim, writable=True), *_arrays(_INT, 1), *_arrays(_FLOAT, ndim)) for ndim in (2, 3)], cache=True)
def scatter_add(target: np.ndarray, index: np.ndarray, values: np.ndarray) -> None:
    """target[index[i]] += values[i] for every i in turn, in place: what np.add.at computes, in
    its order, to the bit, without its per-row overhead (several rows may hit one target row)."""
    for row in range(index.shape[0]):
        target[index[row]] += values[row]


@njit(_INT[:](*_arrays(_INT, 1), *_arrays(_BOOL, 1), *_arrays(types.int16, 1), _INT, _INT), cache=True)
def cells_over(flat: np.ndarray, new: np.ndarray, held: np.ndarray, limit: int, n_cells: int) -> np.ndarray:
    """The cells (owner * n_cells + cell) of the rows `flat` (their owners in order) marked
    `new` whose count of rows `held` is above `limit`, each once, an owner's together in the
    order first met: `let_go_dormant`'s input without a sort."""
    seen_by = np.full(n_cells, -1, dtype=np.int64)
    over = np.empty(flat.shape[0], dtype=np.int64)
    n_over = 0
    for i in range(flat.shape[0]):
        target = flat[i]
        if new[i] and held[target] > limit:
            owner, cell = target // n_cells, target % n_cells
            if seen_by[cell] != owner:
                seen_by[cell] = owner
                over[n_over] = target
                n_over += 1
    return over[:n_over]


@njit(
    types.Tuple((types.int64[:], types.int64[:], types.int64[:]))(*_arrays(_INT, 1, 1, 1, 1), *_arrays(_BOOL, 1), *_arrays(_INT, 1, 1, 1, 1, 1, 1), *_arrays(_BOOL, 1)),
    cache=True,
)
def delivered_rows(
    places: np.ndarray, message: np.ndarray, member_ids: np.ndarray, robots: np.ndarray, taking: np.ndarray, sender_of: np.ndarray,
    recipient_start: np.ndarray, recipients: np.ndarray, variable_start: np.ndarray, carried_start: np.ndarray, variables: np.ndarray,
    carried: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows the messages of a round bring the members of a batch (`RoundMessages.rows`):
    for each (member place, message) pair taken (`places`, `message`, each pair once), if the
    member is `taking` and among the message's recipients (recipients[recipient_start[m]:
    recipient_start[m + 1]], sorted ids), a row per variable the message carries to it. Message
    m has the variables variables[variable_start[m]:variable_start[m + 1]] and `carried`
    (recipients, variables) flattened from carried_start[m]; its entries (eta, lam rows) are
    its true carried entries in order, the messages' one after the other. Returns the rows'
    keys (`row_key`(robots[place], sender, variable)), their entries and their variables'
    places among the messages' variables, pair after pair: in key order when the members'
    robots ascend and each member's messages come in the order of their senders."""
    n_messages = sender_of.shape[0]
    slot_entry = np.empty(recipient_start[n_messages] + 1, dtype=np.int64)
    total = 0
    for m in range(n_messages):
        width = variable_start[m + 1] - variable_start[m]
        for slot in range(recipient_start[m], recipient_start[m + 1]):
            slot_entry[slot] = total
            base = carried_start[m] + (slot - recipient_start[m]) * width
            for v in range(width):
                total += carried[base + v]
    slot_entry[recipient_start[n_messages]] = total
    slot_of = np.full(places.shape[0], -1, dtype=np.int64)
    n_rows = 0
    for i in range(places.shape[0]):
        m, place = message[i], places[i]
        if not taking[place]:
            continue
        low, high = recipient_start[m], recipient_start[m + 1]
        slot = low + np.searchsorted(recipients[low:high], member_ids[place])
        if slot < high and recipients[slot] == member_ids[place]:
            slot_of[i] = slot
            n_rows += slot_entry[slot + 1] - slot_entry[slot]
    key = np.empty(n_rows, dtype=np.int64)
    entry = np.empty(n_rows, dtype=np.int64)
    at_variable = np.empty(n_rows, dtype=np.int64)
    row = 0
    for i in range(places.shape[0]):
        slot = slot_of[i]
        if slot < 0:
            continue
        m = message[i]
        width = variable_start[m + 1] - variable_start[m]
        base = carried_start[m] + (slot - recipient_start[m]) * width
        pair = (robots[places[i]] << (2 * KEY_BITS)) | (sender_of[m] << KEY_BITS)
        at = slot_entry[slot]
        for v in range(width):
            if carried[base + v]:
                key[row] = pair | variables[variable_start[m] + v]
                entry[row] = at
                at_variable[row] = variable_start[m] + v
                at += 1
                row += 1
    return key, entry, at_variable


@njit(_INT(*_arrays(_INT, 1), _INT, _INT, _INT), cache=True)
def _advance(keys: np.ndarray, at: int, end: int, key: int) -> int:
    """The first of keys[at:end] (sorted) not below `key`: a few steps one by one, where the
    cells a pair sends are dense, then a binary search, where they are few among many rows."""
    for _ in range(8):
        if at == end or keys[at] >= key:
            return at
        at += 1
    return at + np.searchsorted(keys[at:end], key)


@njit(
    types.Tuple((types.int64[:], types.int64[:], types.float64[:, :], types.float64[:, :]))(
        *_arrays(_BOOL, 1), *_arrays(_INT, 1, 1, 1, 1, 1, 1, 1), *_arrays(_FLOAT, 2, 2, 3, 3, 3, 3), *_arrays(_INT, 1, 1),
        *_arrays(_FLOAT, 2, 2), *_arrays(_INT, 1, 1), *_arrays(_FLOAT, 2, 2), _FLOAT,
    ),
    cache=True,
)
def remaining_beliefs(
    whole: np.ndarray, place: np.ndarray, own_start: np.ndarray, own_cell: np.ndarray, pair_start: np.ndarray,
    pair_cell: np.ndarray, owner: np.ndarray, pair_key: np.ndarray, prior_eta: np.ndarray, prior_lam: np.ndarray,
    sensor_eta: np.ndarray, sensor_lam: np.ndarray, sum_eta: np.ndarray, sum_lam: np.ndarray, main_key: np.ndarray,
    main_heard: np.ndarray, main_eta: np.ndarray, main_lam: np.ndarray, recent_key: np.ndarray, recent_heard: np.ndarray,
    recent_eta: np.ndarray, recent_lam: np.ndarray, rounding: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What each (owner, recipient) pair p sends: of every cell if `whole[p]`, else of the
    cells its owner names, own_cell[own_start[q]:own_start[q + 1]] for the owner's place
    q = place[p], and those named for the pair, pair_cell[pair_start[p]:pair_start[p + 1]]
    (each sorted and distinct; the two merged): the owner's diagonal belief (`refresh_means`:
    the prior (cells, d), plus the sensor sum, plus the consensus sum (robots, cells, d)) less
    the message of the pair's row for the cell, if held, in either
    level of rows (`main_*` and `recent_*`, each sorted by key; a pair's row for cell c has the
    key `pair_key` + c; a row whose `heard` is negative was let go, and is not held); where
    what remains of a precision is at most `rounding` times the belief's, it is zero, with its
    eta. Returns (pair, cell, eta, lam) of the entries that carry anything, in pair then cell
    order. A pair's rows are one run of each level, walked with its cells (`_advance`)."""
    n_pairs = pair_key.shape[0]
    n_cells, d = sum_eta.shape[1], sum_eta.shape[2]
    total = 0
    for p in range(n_pairs):
        if whole[p]:
            total += n_cells
        else:
            total += own_start[place[p] + 1] - own_start[place[p]] + pair_start[p + 1] - pair_start[p]
    out_pair = np.empty(total, dtype=np.int64)
    out_cell = np.empty(total, dtype=np.int64)
    out_eta = np.empty((total, d))
    out_lam = np.empty((total, d))
    # The cells the owner of the latest whole-map pair knows (a belief not all zero), found
    # once for all its pairs, which follow one another: a cell nothing is known of sends nothing.
    known = np.empty(n_cells, dtype=np.int64)
    n_known, known_owner = 0, -1
    count = 0
    for p in range(n_pairs):
        o = owner[p]
        if whole[p] and o != known_owner:
            n_known, known_owner = 0, o
            for cell in range(n_cells):
                for k in range(d):
                    if prior_eta[cell, k] + sensor_eta[o, cell, k] + sum_eta[o, cell, k] != 0.0 or (
                        prior_lam[cell, k] + sensor_lam[o, cell, k] + sum_lam[o, cell, k] != 0.0
                    ):
                        known[n_known] = cell
                        n_known += 1
                        break
        base = pair_key[p]
        row, row_end = np.searchsorted(main_key, base), np.searchsorted(main_key, base + (1 << KEY_BITS))
        recent_row, recent_end = np.searchsorted(recent_key, base), np.searchsorted(recent_key, base + (1 << KEY_BITS))
        i, i_end = own_start[place[p]], own_start[place[p] + 1]
        j, j_end = pair_start[p], pair_start[p + 1]
        next_cell = 0
        while True:
            if whole[p]:
                if next_cell == n_known:
                    break
                cell = known[next_cell]
                next_cell += 1
            elif i < i_end and (j == j_end or own_cell[i] <= pair_cell[j]):
                cell = own_cell[i]
                i += 1
                if j < j_end and pair_cell[j] == cell:
                    j += 1
            elif j < j_end:
                cell = pair_cell[j]
                j += 1
            else:
                break
            key = base + cell
            row = _advance(main_key, row, row_end, key)
            recent_row = _advance(recent_key, recent_row, recent_end, key)
            row_eta, row_lam, at = main_eta, main_lam, row
            held = row < row_end and main_key[row] == key and main_heard[row] >= 0
            if not held and recent_row < recent_end and recent_key[recent_row] == key and recent_heard[recent_row] >= 0:
                row_eta, row_lam, at, held = recent_eta, recent_lam, recent_row, True
            carries = False
            for k in range(d):
                e = prior_eta[cell, k] + sensor_eta[o, cell, k] + sum_eta[o, cell, k]
                precision = prior_lam[cell, k] + sensor_lam[o, cell, k] + sum_lam[o, cell, k]
                if held:
                    remaining = precision - row_lam[at, k]
                    if remaining <= rounding * precision:
                        e, remaining = 0.0, 0.0
                    else:
                        e = e - row_eta[at, k]
                    precision = remaining
                out_eta[count, k] = e
                out_lam[count, k] = precision
                carries |= precision != 0.0 or e != 0.0
            if carries:
                out_pair[count] = p
                out_cell[count] = cell
                count += 1
    return out_pair[:count], out_cell[:count], out_eta[:count], out_lam[:count]


@njit(cache=True)
def _name_cells(
    robot: int, named: np.ndarray, prior: np.ndarray, sensor: np.ndarray, consensus: np.ndarray, precision_before: np.ndarray,
    growth: float, out: np.ndarray, at: int,
) -> int:
    """How many cells the robot names (`with_news`), writing them from out[at] unless `out` is
    empty (the pass that counts)."""
    i, count = 0, 0
    for cell in range(prior.shape[0]):
        is_named = i < named.shape[0] and named[i] == cell
        if is_named:
            i += 1
        if is_named or prior[cell] + sensor[robot, cell] + consensus[robot, cell] > growth * precision_before[robot, cell]:
            if out.shape[0]:
                out[at + count] = cell
            count += 1
    return count


@njit(types.Tuple((types.int64[:], types.int64[:]))(*_arrays(_INT, 1, 1, 1), *_arrays(_FLOAT, 1, 2, 2, 2), _FLOAT), cache=True)
def with_news(
    robots: np.ndarray, near_start: np.ndarray, near_cell: np.ndarray, prior: np.ndarray, sensor: np.ndarray,
    consensus: np.ndarray, precision_before: np.ndarray, growth: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The cells each of `robots` names: those it names already, near_cell[near_start[q]:
    near_start[q + 1]] for robot robots[q] (sorted), and its news, the cells whose precision
    (`prior` (cells), plus `sensor`, plus `consensus` (robots of the process, cells)) is more
    than `growth` times `precision_before`; sorted and distinct, as (starts, cells) in the same
    form. One pass over each robot's cells counts them, one writes them: no (robots, cells) table."""
    n_robots = robots.shape[0]
    starts = np.zeros(n_robots + 1, dtype=np.int64)
    nothing = np.empty(0, dtype=np.int64)
    for q in range(n_robots):
        named = near_cell[near_start[q] : near_start[q + 1]]
        starts[q + 1] = starts[q] + _name_cells(robots[q], named, prior, sensor, consensus, precision_before, growth, nothing, 0)
    cells = np.empty(starts[n_robots], dtype=np.int64)
    for q in range(n_robots):
        named = near_cell[near_start[q] : near_start[q + 1]]
        _name_cells(robots[q], named, prior, sensor, consensus, precision_before, growth, cells, starts[q])
    return starts, cells


@njit(
    types.Tuple((types.int64[:], types.int64[:], types.boolean[:], types.int64[:], types.int64[:]))(*_arrays(_INT, 1, 1, 1), _INT),
    cache=True,
)
def message_layout(
    pair: np.ndarray, cell: np.ndarray, firsts: np.ndarray, n_cells: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The layout of each sender's message from its entries (`pair`, `cell`, in pair then cell
    order), sender s having the pairs `firsts[s]` to `firsts[s + 1]`, one per recipient: the
    sorted cells any of its recipients gets (its variables) and which recipient gets which
    (carried, recipients x variables). Returns (variables, where each sender's start, carried
    flattened row by row, where each sender's start, where each sender's entries start), each
    with a last bound at the end."""
    n_senders = firsts.shape[0] - 1
    wanted = np.zeros(n_cells, dtype=np.bool_)
    place = np.empty(n_cells, dtype=np.int64)
    variables = np.empty(cell.shape[0], dtype=np.int64)
    variable_starts = np.zeros(n_senders + 1, dtype=np.int64)
    carried_starts = np.zeros(n_senders + 1, dtype=np.int64)
    bounds = np.searchsorted(pair, firsts)
    n_variables = 0
    for s in range(n_senders):
        start = n_variables
        for entry in range(bounds[s], bounds[s + 1]):
            wanted[cell[entry]] = True
        for c in range(n_cells):
            if wanted[c]:
                variables[n_variables] = c
                n_variables += 1
                wanted[c] = False
        variable_starts[s + 1] = n_variables
        carried_starts[s + 1] = carried_starts[s] + (firsts[s + 1] - firsts[s]) * (n_variables - start)
    carried = np.zeros(carried_starts[n_senders], dtype=np.bool_)
    for s in range(n_senders):
        width = variable_starts[s + 1] - variable_starts[s]
        for c in range(variable_starts[s], variable_starts[s + 1]):
            place[variables[c]] = c - variable_starts[s]
        for entry in range(bounds[s], bounds[s + 1]):
            carried[carried_starts[s] + (pair[entry] - firsts[s]) * width + place[cell[entry]]] = True
    return variables[:n_variables], variable_starts, carried, carried_starts, bounds


@njit(
    types.void(
        *_arrays(_BOOL, 1), *_arrays(_INT, 1, 1, 1), *_arrays(_FLOAT, 2, 2, 1, 2), *_arrays(_FLOAT, 2, 2, 2, 2, 2, 2, writable=True),
        *_arrays(_INT, 1, writable=True),
    ),
    cache=True, error_model="numpy",
)
def consensus_update(
    in_recent: np.ndarray, rows: np.ndarray, flat: np.ndarray, owner: np.ndarray, remote_eta: np.ndarray,
    remote_lam: np.ndarray, eta_f: np.ndarray, lam_f: np.ndarray, main_eta: np.ndarray, main_lam: np.ndarray,
    recent_eta: np.ndarray, recent_lam: np.ndarray, sum_eta: np.ndarray, sum_lam: np.ndarray, non_finite: np.ndarray,
) -> None:
    """New messages of consensus rows to their owners' cells (row `rows[i]` of the recent level
    where `in_recent[i]`, else of the main one; `flat` into the sums, `owner` robot), from the
    neighbours' sides `remote_eta` and the diagonals `remote_lam`, (m, d), through the
    potential `eta_f` (2d,), `lam_f` (2d, 2d) that every row shares, whose blocks are diagonal:
    the Schur complement is elementwise. Each message replaces the row's last in its level's
    `*_eta`, `*_lam` and adds itself less that one to the sums, row after row; a message that
    is not finite becomes zero and is counted in `non_finite[owner]`.

    The precision is written as (own * other - cross^2 + own * incoming) / (other + incoming):
    for a consensus factor (own * other - cross^2 = 0 exactly) a flat incoming component (zero
    precision, zero eta) gives exactly a zero message, so a cell nobody measured stays exactly
    uninformed however often it is passed around."""
    d = main_eta.shape[1]
    new_eta = np.empty(d)
    new_lam = np.empty(d)
    for i in range(rows.shape[0]):
        finite = True
        for k in range(d):
            own, cross, other = lam_f[k, k], lam_f[k, d + k], lam_f[d + k, d + k]
            inverse = 1.0 / (other + remote_lam[i, k])
            new_lam[k] = (own * other - cross * cross + own * remote_lam[i, k]) * inverse
            new_eta[k] = eta_f[k] - cross * ((eta_f[d + k] + remote_eta[i, k]) * inverse)
            finite &= np.isfinite(new_eta[k]) and np.isfinite(new_lam[k])
        if not finite:
            new_eta[:] = 0.0
            new_lam[:] = 0.0
            non_finite[owner[i]] += 1
        msg_eta, msg_lam = (recent_eta, recent_lam) if in_recent[i] else (main_eta, main_lam)
        row, target = rows[i], flat[i]
        for k in range(d):
            sum_eta[target, k] += new_eta[k] - msg_eta[row, k]
            sum_lam[target, k] += new_lam[k] - msg_lam[row, k]
            msg_eta[row, k] = new_eta[k]
            msg_lam[row, k] = new_lam[k]


@njit(
    types.int64[:](
        *_arrays(_INT, 1, 1), _INT, _INT, _INT, *_arrays(_INT, 1), *_arrays(_INT, 1, writable=True), *_arrays(_FLOAT, 2, 2, writable=True),
        *_arrays(_INT, 1), *_arrays(_INT, 1, writable=True), *_arrays(_FLOAT, 2, 2, 2, 2, writable=True), *_arrays(types.int16, 1, writable=True),
    ),
    cache=True,
)
def let_go_dormant(
    over: np.ndarray, live_from: np.ndarray, limit: int, component: int, n_cells: int, main_key: np.ndarray, main_heard: np.ndarray,
    main_eta: np.ndarray, main_lam: np.ndarray, recent_key: np.ndarray, recent_heard: np.ndarray, recent_eta: np.ndarray,
    recent_lam: np.ndarray, sum_eta: np.ndarray, sum_lam: np.ndarray, held: np.ndarray,
) -> np.ndarray:
    """Bring every cell `over` (owner * n_cells + cell, distinct, an owner's together) back to at most
    `limit` consensus rows: of the owner's rows for the cell, in either level (`main_*`,
    `recent_*`, sorted by key, owner in the key's top bits), those heard at or after
    `live_from[owner]` stay, and then those whose message is the most precise on `component`
    (equal ones: the most recently heard, then by neighbour id) until `limit` rows stay; the
    others are let go: their message leaves the
    cell's sum and the row, whose `heard` becomes -1, and the cell's count `held` drops. An
    owner's rows are walked once, both levels, for all its cells over. Returns the cells of
    the rows let go, one entry a row."""
    shift = 2 * KEY_BITS
    mask = (1 << KEY_BITS) - 1
    d = main_eta.shape[1]
    group_of = np.full(n_cells, -1, dtype=np.int64)
    let_go = np.empty(over.shape[0], dtype=np.int64)
    n_let_go = 0
    start = 0
    while start < over.shape[0]:
        owner = over[start] // n_cells
        stop = start
        while stop < over.shape[0] and over[stop] // n_cells == owner:
            group_of[over[stop] % n_cells] = stop - start
            stop += 1
        n_groups = stop - start
        low, high = owner << shift, (owner + 1) << shift
        main_low, main_high = np.searchsorted(main_key, low), np.searchsorted(main_key, high)
        recent_low, recent_high = np.searchsorted(recent_key, low), np.searchsorted(recent_key, high)
        n = 0
        for row in range(main_low, main_high):
            n += group_of[main_key[row] & mask] >= 0 and main_heard[row] >= 0
        for row in range(recent_low, recent_high):
            n += group_of[recent_key[row] & mask] >= 0 and recent_heard[row] >= 0
        key = np.empty(n, dtype=np.int64)
        heard = np.empty(n, dtype=np.int64)
        precision = np.empty(n)
        level = np.empty(n, dtype=np.int64)
        at = np.empty(n, dtype=np.int64)
        n = 0
        for which, keys, heards, lams, low_row, high_row in (
            (0, main_key, main_heard, main_lam, main_low, main_high), (1, recent_key, recent_heard, recent_lam, recent_low, recent_high),
        ):
            for row in range(low_row, high_row):
                if group_of[keys[row] & mask] >= 0 and heards[row] >= 0:
                    key[n], heard[n], precision[n], level[n], at[n] = keys[row], heards[row], lams[row, component], which, row
                    n += 1
        # The candidates by cell (a counting sort), then each cell's few by insertion: the most
        # precise first, then the most recently heard, then the lowest key (neighbour id).
        first = np.zeros(n_groups + 1, dtype=np.int64)
        for i in range(n):
            first[group_of[key[i] & mask] + 1] += 1
        for g in range(n_groups):
            first[g + 1] += first[g]
        filled = first[:n_groups].copy()
        order = np.empty(n, dtype=np.int64)
        for i in range(n):
            g = group_of[key[i] & mask]
            order[filled[g]] = i
            filled[g] += 1
        for g in range(n_groups):
            for i in range(first[g] + 1, first[g + 1]):
                row = order[i]
                j = i
                while j > first[g]:
                    other = order[j - 1]
                    if precision[other] > precision[row] or (precision[other] == precision[row] and (
                            heard[other] > heard[row] or (heard[other] == heard[row] and key[other] < key[row]))):
                        break
                    order[j] = other
                    j -= 1
                order[j] = row
        if let_go.shape[0] < n_let_go + n:
            grown = np.empty(2 * (n_let_go + n), dtype=np.int64)
            grown[:n_let_go] = let_go[:n_let_go]
            let_go = grown
        kept, previous_cell = 0, -1
        for i in range(n):
            row = order[i]
            cell = key[row] & mask
            if cell != previous_cell:
                kept, previous_cell = 0, cell
            if heard[row] >= live_from[owner] or kept < limit:
                kept += 1
                continue
            msg_eta, msg_lam, heards = (recent_eta, recent_lam, recent_heard) if level[row] else (main_eta, main_lam, main_heard)
            r, target = at[row], owner * n_cells + cell
            for k in range(d):
                sum_eta[target, k] -= msg_eta[r, k]
                sum_lam[target, k] -= msg_lam[r, k]
                msg_eta[r, k] = 0.0
                msg_lam[r, k] = 0.0
            heards[r] = -1
            held[target] -= 1
            let_go[n_let_go] = target
            n_let_go += 1
        for i in range(start, stop):
            group_of[over[i] % n_cells] = -1
        start = stop
    return let_go[:n_let_go]


@njit(
    types.void(*_arrays(_INT, 1), *_arrays(_FLOAT, 2, 2, 2, 2, 2, 2), *_arrays(_FLOAT, 2, writable=True)),
    cache=True, error_model="numpy",
)
def refresh_means(
    flat: np.ndarray, prior_eta: np.ndarray, prior_lam: np.ndarray, sensor_eta: np.ndarray, sensor_lam: np.ndarray,
    sum_eta: np.ndarray, sum_lam: np.ndarray, mean: np.ndarray,
) -> None:
    """The means of the variables `flat` (any order, repeats allowed), in place, from their
    diagonal beliefs: the prior, plus the sensor sum, plus the consensus sum; each component
    eta / lam where that is a number, else (zero precision: nothing known; or a precision so
    small that the division overflows) the mean it had. The prior is every robot's, one row a
    cell: variable v's is row v modulo their number."""
    d = mean.shape[1]
    n_cells = prior_eta.shape[0]
    for i in range(flat.shape[0]):
        v = flat[i]
        cell = v % n_cells
        for k in range(d):
            e = prior_eta[cell, k] + sensor_eta[v, k] + sum_eta[v, k]
            p = prior_lam[cell, k] + sensor_lam[v, k] + sum_lam[v, k]
            if p != 0.0:
                m = e / p
                if np.isfinite(m):
                    mean[v, k] = m


@njit(
    [types.void(*_arrays(dtype, 2, writable=True), *_arrays(dtype, 2), *_arrays(_INT, 1), *_arrays(dtype, 2)) for dtype in (_INT, _FLOAT)],
    cache=True,
)
def insert_rows(merged: np.ndarray, held: np.ndarray, before: np.ndarray, added: np.ndarray) -> None:
    """`merged` (n + k, w): the `held` rows (n, w) with row i of `added` (k, w) before held row
    `before[i]` (non-decreasing, n for after the last), in one pass, as np.insert orders them,
    number by number (a row assigned as an array view is a view made per row)."""
    n, w = held.shape
    k = added.shape[0]
    row = 0
    for i in range(k):
        stop = before[i]
        for r in range(row, stop):
            for c in range(w):
                merged[r + i, c] = held[r, c]
        row = stop
        for c in range(w):
            merged[row + i, c] = added[i, c]
    for r in range(row, n):
        for c in range(w):
            merged[r + k, c] = held[r, c]


@njit(
    types.void(
        *_arrays(_INT, 1), *_arrays(_FLOAT, 3), _INT, _INT, _BOOL, *_arrays(_FLOAT, 2, 2), _FLOAT, *_arrays(_INT, 1, writable=True),
        *_arrays(_INT, 1, writable=True), *_arrays(_FLOAT, 1, writable=True), *_arrays(_BOOL, 1, writable=True),
    ),
    cache=True,
)
def goal_targets(
    rows: np.ndarray, mean: np.ndarray, psi: int, zeta: int, keep_target: bool, positions: np.ndarray, centres: np.ndarray,
    equally_near: float, cell: np.ndarray, lowest: np.ndarray, lowest_psi: np.ndarray, exploring: np.ndarray,
) -> None:
    """The Goal layers' targets read from the Information beliefs `mean` (robots, cells, d), row
    `rows[i]` for robot i, in one pass over its cells (no copy of the beliefs): the cell of
    lowest psi mean (the first of equals) and its psi; whether some cell is unvisited (zeta mean
    not above 0); and, in place in `cell`, the exploration cell: kept if `keep_target` and still
    unvisited, else the unvisited cell nearest the robot at `positions[i]`, the lowest-indexed
    of those within `equally_near` m^2 of the nearest squared distance; -1 when every cell is
    visited."""
    n_cells = mean.shape[1]
    for i in range(rows.shape[0]):
        r = rows[i]
        low, best, any_unvisited = 0, mean[r, 0, psi], False
        for c in range(n_cells):
            value = mean[r, c, psi]
            if value < best:
                low, best = c, value
            if not mean[r, c, zeta] > 0.0:
                any_unvisited = True
        lowest[i], lowest_psi[i], exploring[i] = low, best, any_unvisited
        if not any_unvisited:
            cell[i] = -1
            continue
        held = cell[i]
        if keep_target and held != -1 and not mean[r, held, zeta] > 0.0:
            continue
        x, y = positions[i, 0], positions[i, 1]
        nearest = np.inf
        for c in range(n_cells):
            if not mean[r, c, zeta] > 0.0:
                dx, dy = centres[c, 0] - x, centres[c, 1] - y
                nearest = min(nearest, dx * dx + dy * dy)
        for c in range(n_cells):
            if not mean[r, c, zeta] > 0.0:
                dx, dy = centres[c, 0] - x, centres[c, 1] - y
                if dx * dx + dy * dy <= nearest + equally_near:
                    cell[i] = c
                    break
