"""What the layers share: a layer's outgoing message, the rows incoming messages bring to a
table of inter-robot factors, and grouping robots' layers by the process-wide arrays that hold
them, to compute each group at once."""

from __future__ import annotations

from typing import Callable

import numpy as np

from transport.codec import MessagePart

from ..gbp.graph import pair_key

# A layer's message as its robot hands it to the link: (variables, means, carried, eta, lam).
Outgoing = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def to_every_recipient(variables: np.ndarray, mean: np.ndarray, eta: np.ndarray, lam: np.ndarray) -> Outgoing:
    """The outgoing form (variables, mean, carried, eta, lam) of a layer that sends every
    recipient the same n variables (at least one), from its messages recipient after recipient,
    (r * n, d) and (r * n, d, d)."""
    n = len(variables)
    return variables, mean, np.ones((len(eta) // n, n), dtype=bool), eta, lam


def remote_sides(blocks: list[tuple[int, int, MessagePart]], d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rows that the parts of messages bring to a table of inter-robot factors
    (`InterRobotRows`): for each (owner, sender, part), a row per variable of the part. Returns
    their keys, and the remote sides (eta, lam, mean) of the rows; a part without means
    brings zero means."""
    if not blocks:
        return np.zeros(0, dtype=np.int64), np.zeros((0, d)), np.zeros((0, d, d)), np.zeros((0, d))
    key = np.concatenate([pair_key(owner, sender) + part.variables for owner, sender, part in blocks])
    eta = np.concatenate([part.eta for _, _, part in blocks])
    lam = np.concatenate([part.lam for _, _, part in blocks])
    mean = np.concatenate([part.mean if part.mean is not None else np.zeros((len(part.variables), d)) for _, _, part in blocks])
    return key, eta, lam, mean


def by_process(layers: list) -> list[tuple[object, list[int]]]:
    """The layers grouped by the process-wide arrays that hold them (each layer's `layers`):
    for each, those arrays and the places of its layers in the list, in order."""
    groups: dict[int, tuple[object, list[int]]] = {}
    for index, layer in enumerate(layers):
        groups.setdefault(id(layer.layers), (layer.layers, []))[1].append(index)
    return list(groups.values())


def per_process(layers: list, compute: Callable[[object, list[int]], list]) -> list:
    """`compute(arrays, places)` for each process-wide arrays that hold some of `layers`
    (`by_process`), which returns a result for each of its layers; the results in the layers'
    order."""
    results = [None] * len(layers)
    for batch, indices in by_process(layers):
        for index, result in zip(indices, compute(batch, indices)):
            results[index] = result
    return results
