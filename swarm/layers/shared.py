"""What the layers share: a layer's outgoing message, and grouping robots' layers by the
process-wide arrays that hold them (Information and Planning), to compute each group at once."""

from __future__ import annotations

from typing import Callable

import numpy as np

# A layer's message as its robot hands it to the link: (variables, means, carried, eta, lam).
Outgoing = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def to_every_recipient(variables: np.ndarray, mean: np.ndarray, eta: np.ndarray, lam: np.ndarray) -> Outgoing:
    """The outgoing form (variables, mean, carried, eta, lam) of a layer that sends every
    recipient the same n variables (at least one), from its messages recipient after recipient,
    (r * n, d) and (r * n, d, d)."""
    n = len(variables)
    return variables, mean, np.ones((len(eta) // n, n), dtype=bool), eta, lam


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
