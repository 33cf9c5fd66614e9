"""Compiled GBP kernels (numba) that no one layer owns: small dense solves, the messages of a
chain of pairwise factors (Schur complements), factor potentials linearised, the distance
factor's potentials, the rows shared with neighbours (their messages to the owner, the messages
sent, their merge when a round's messages come), the rows a round's messages bring, and
scatter-adds. Each layer's own kernels sit beside it (`swarm.layers.*_kernels`); all build on
`swarm.gbp.jit` (`njit`, `array_types`, `solve_in_place`).

As numpy calls, the overhead of each call, or of the gathers and masks between them, outweighs
the arithmetic of these small systems and scattered rows; here each kernel is one loop over
every robot or row of a process. Each has explicit signatures (arrays of any layout), so
importing a kernel module compiles its kernels, or loads them from numba's cache on disk
(`cache=True`): a host imports them all before its first round (`swarm.engine.load_kernels`),
and nothing compiles mid-run, whatever arrays a caller passes.

Division by zero follows numpy (`error_model="numpy"`): a singular system gives non-finite
numbers, which the callers zero or count, as the numpy kernels do.
"""

from __future__ import annotations

import numpy as np
from numba import types

from .graph import KEY_BITS
from .jit import BOOL, FLOAT, INT, array_types, njit, solve_in_place


@njit(
    types.void(
        *array_types(INT, 1), *array_types(FLOAT, 3, 4), *array_types(FLOAT, 4, 5, writable=True), *array_types(FLOAT, 2, 3, 2, 3, 3),
        *array_types(INT, 1, writable=True),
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
                solve_in_place(a, b)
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


@njit(types.void(*array_types(FLOAT, 3, 3, 2, 2), *array_types(FLOAT, 2, 3, writable=True)), cache=True, error_model="numpy")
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


@njit(types.void(*array_types(FLOAT, 2), INT, FLOAT, FLOAT, *array_types(FLOAT, 2, 3, writable=True)), cache=True, error_model="numpy")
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


@njit(types.void(*array_types(FLOAT, 2, 3, 2, 3), *array_types(FLOAT, 2, 3, writable=True), *array_types(BOOL, 1, writable=True)), cache=True, error_model="numpy")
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
        solve_in_place(a, b)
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
        *array_types(INT, 1, 1), *array_types(FLOAT, 3, 4), *array_types(INT, 1), *array_types(FLOAT, 2, 3), INT,
        *array_types(FLOAT, 2, 3, writable=True),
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
        *array_types(BOOL, 1), *array_types(INT, 1), *array_types(FLOAT, 2, 3, 2, 3, 2), *array_types(INT, 1, 1), *array_types(FLOAT, 2, 3, 2),
        *array_types(INT, 1, writable=True), *array_types(FLOAT, 2, 3, 2, 3, 2, writable=True),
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


@njit([types.void(*array_types(FLOAT, ndim, writable=True), *array_types(INT, 1), *array_types(FLOAT, ndim)) for ndim in (2, 3)], cache=True)
def scatter_add(target: np.ndarray, index: np.ndarray, values: np.ndarray) -> None:
    """target[index[i]] += values[i] for every i in turn, in place: what np.add.at computes, in
    its order, to the bit, without its per-row overhead (several rows may hit one target row)."""
    for row in range(index.shape[0]):
        target[index[row]] += values[row]


@njit(
    types.Tuple((types.int64[:], types.int64[:], types.int64[:]))(*array_types(INT, 1, 1, 1, 1), *array_types(BOOL, 1), *array_types(INT, 1, 1, 1, 1, 1, 1), *array_types(BOOL, 1)),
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


@njit(
    [types.void(*array_types(dtype, 2, writable=True), *array_types(dtype, 2), *array_types(INT, 1), *array_types(dtype, 2)) for dtype in (INT, FLOAT)],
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


