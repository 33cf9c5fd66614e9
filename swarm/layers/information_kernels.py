"""The Information layer's compiled kernels (numba; see `swarm.gbp.compiled` for why and how):
its consensus rows' messages and the means they make, what goes to each neighbour (the cells a
pair sends, news, the messages' layout), which cells a round's rows put over their limit, and
which dormant rows to let go."""

from __future__ import annotations

import numpy as np
from numba import types

from ..gbp.jit import BOOL, FLOAT, INT, array_types, njit
from ..gbp.graph import KEY_BITS


@njit(INT[:](*array_types(INT, 1), *array_types(BOOL, 1), *array_types(types.int16, 1), INT, INT), cache=True)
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


@njit(INT(*array_types(INT, 1), INT, INT, INT), cache=True)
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
        *array_types(BOOL, 1), *array_types(INT, 1, 1, 1, 1, 1, 1, 1), *array_types(FLOAT, 2, 2, 3, 3, 3, 3), *array_types(INT, 1, 1),
        *array_types(FLOAT, 2, 2), *array_types(INT, 1, 1), *array_types(FLOAT, 2, 2), FLOAT,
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


@njit(types.Tuple((types.int64[:], types.int64[:]))(*array_types(INT, 1, 1, 1), *array_types(FLOAT, 1, 2, 2, 2), FLOAT), cache=True)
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
    types.Tuple((types.int64[:], types.int64[:], types.boolean[:], types.int64[:], types.int64[:]))(*array_types(INT, 1, 1, 1), INT),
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
        *array_types(BOOL, 1), *array_types(INT, 1, 1, 1), *array_types(FLOAT, 2, 2, 1, 2), *array_types(FLOAT, 2, 2, 2, 2, 2, 2, writable=True),
        *array_types(INT, 1, writable=True),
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
        *array_types(INT, 1, 1), INT, INT, INT, *array_types(INT, 1), *array_types(INT, 1, writable=True), *array_types(FLOAT, 2, 2, writable=True),
        *array_types(INT, 1), *array_types(INT, 1, writable=True), *array_types(FLOAT, 2, 2, 2, 2, writable=True), *array_types(types.int16, 1, writable=True),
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
    types.void(*array_types(INT, 1), *array_types(FLOAT, 2, 2, 2, 2, 2, 2), *array_types(FLOAT, 2, writable=True)),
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
