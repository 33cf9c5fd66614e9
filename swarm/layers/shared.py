"""What the layers share: turning neighbours' messages into inter-robot factor rows (Goal and
Planning; the Information layers keep theirs in one table, `information.ConsensusRows`), a
layer's outgoing message, and grouping robots' layers by the process-wide arrays that hold them
(Information and Planning)."""

from __future__ import annotations

import numpy as np

from transport.codec import LayerMessage

from ..gbp.graph import InterRobotStack


def receive_messages(
    stack: InterRobotStack,
    robot_id: int,
    messages: list[LayerMessage],
    neighbours: np.ndarray,
    forget_unaddressed: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Load the neighbours' latest variable-to-factor messages into `stack`.

    A neighbour that addressed nothing to this robot adds no rows; a neighbour that sent
    nothing this round keeps its rows; robots no longer neighbours lose theirs. With
    `forget_unaddressed` (Planning, whose robots address only the neighbours within reach) a
    neighbour that addressed others only loses its rows too: it holds no half of them any more.
    Returns the deleted rows (variable, msg_eta, msg_lam).
    """
    d = stack.kind.dim
    parts = [(m.sender, part) for m in messages if (part := m.part(robot_id)) is not None]
    gone = set()
    if forget_unaddressed and len(parts) < len(messages):
        gone = {m.sender for m in messages} - {sender for sender, _ in parts}
    # A neighbour that addressed this robot with nothing has no rows left, as one that leaves
    # some variables out has none of those.
    gone |= {sender for sender, part in parts if not len(part.variables)}
    if gone:
        neighbours = np.array([n for n in neighbours.tolist() if n not in gone], dtype=np.int64)
    if parts:
        neighbour = np.repeat([sender for sender, _ in parts], [p.variables.shape[0] for _, p in parts])
        variable = np.concatenate([p.variables for _, p in parts])
        eta = np.concatenate([p.eta for _, p in parts])
        lam = np.concatenate([p.lam for _, p in parts])
        mean = np.concatenate([p.mean if p.mean is not None else np.zeros((p.variables.shape[0], d)) for _, p in parts])
    else:
        neighbour = variable = np.zeros(0, dtype=np.int64)
        eta, mean = np.zeros((0, d)), np.zeros((0, d))
        lam = np.zeros((0, d, d))
    return stack.receive(neighbour, variable, eta, lam, mean, keep=neighbours)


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
