"""What the three layers share: turning neighbours' messages into inter-robot factor rows, and
beliefs into messages for the neighbours."""

from __future__ import annotations

import numpy as np

from transport.codec import LayerMessage

from ..gbp.graph import Beliefs, InterRobotStack


def receive_messages(
    stack: InterRobotStack, robot_id: int, messages: list[LayerMessage], neighbours: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Load the neighbours' latest variable-to-factor messages into `stack`.

    A neighbour that addressed nothing to this robot yet (it has not heard it) adds no rows; a
    neighbour that sent nothing this round keeps its rows; robots no longer neighbours lose
    theirs. Returns the deleted rows (variable, msg_eta, msg_lam).
    """
    d = stack.kind.dim
    parts = [m for m in messages if robot_id in m.outbox]
    if parts:
        neighbour = np.concatenate([np.full(m.variables.shape[0], m.sender) for m in parts])
        variable = np.concatenate([m.variables for m in parts])
        eta = np.concatenate([m.outbox[robot_id][0] for m in parts])
        lam = np.concatenate([m.outbox[robot_id][1] for m in parts])
        mean = np.concatenate(
            [m.mean if m.mean.shape[0] else np.zeros((m.variables.shape[0], d)) for m in parts]
        )
    else:
        neighbour = variable = np.zeros(0, dtype=np.int64)
        eta, lam, mean = np.zeros((0, d)), np.zeros((0, d, d)), np.zeros((0, d))
    return stack.receive(neighbour, variable, eta, lam, mean, keep=neighbours)


def outgoing_messages(
    stack: InterRobotStack, beliefs: Beliefs, variables: np.ndarray, neighbours: np.ndarray
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Variable-to-factor messages of `variables` for each neighbour."""
    return {int(j): stack.outgoing(beliefs, int(j), variables) for j in neighbours}
