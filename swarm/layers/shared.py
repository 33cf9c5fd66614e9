"""What the layers share: the form of a layer's outgoing message."""

from __future__ import annotations

import numpy as np

# A layer's message as its robot hands it to the link: (variables, means, carried, eta, lam).
Outgoing = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def to_every_recipient(variables: np.ndarray, mean: np.ndarray, eta: np.ndarray, lam: np.ndarray) -> Outgoing:
    """The outgoing form (variables, mean, carried, eta, lam) of a layer that sends every
    recipient the same n variables (at least one), from its messages recipient after recipient,
    (r * n, d) and (r * n, d, d)."""
    n = len(variables)
    return variables, mean, np.ones((len(eta) // n, n), dtype=bool), eta, lam
