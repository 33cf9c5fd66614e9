"""What the layers share: a layer's outgoing message, and grouping robots' layers by the
process-wide arrays that hold them (Information and Planning)."""

from __future__ import annotations

import numpy as np

from transport.codec import LayerMessage



# A layer's message as its robot hands it to the link: (variables, means, carried, eta, lam).
Outgoing = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def to_every_recipient(variables: np.ndarray, mean: np.ndarray, eta: np.ndarray, lam: np.ndarray) -> Outgoing:
    """The outgoing form (variables, mean, carried, eta, lam) of a layer that sends every
    recipient the same variables, from its messages laid out per recipient, (r, n, d) and
    (r, n, d, d)."""
    r, n = eta.shape[:2]
    return variables, mean, np.ones((r, n), dtype=bool), eta.reshape(r * n, *eta.shape[2:]), lam.reshape(r * n, *lam.shape[2:])


def by_process(layers: list) -> list[tuple[object, list[int]]]:
    """The layers grouped by the process-wide arrays that hold them (each layer's `layers`):
    for each, those arrays and the places of its layers in the list, in order."""
    groups: dict[int, tuple[object, list[int]]] = {}
    for index, layer in enumerate(layers):
        groups.setdefault(id(layer.layers), (layer.layers, []))[1].append(index)
    return list(groups.values())
