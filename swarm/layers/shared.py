"""What the layers share: turning neighbours' messages into inter-robot factor rows, and the
batched iteration of a layer whose only messages are those of its inter-robot rows."""

from __future__ import annotations

import numpy as np

from transport.codec import LayerMessage

from ..gbp.graph import InterRobotStack, update_inter_together
from ..gbp.kernels import full_precisions


def receive_messages(
    stack: InterRobotStack,
    robot_id: int,
    messages: list[LayerMessage],
    neighbours: np.ndarray,
    forget_unaddressed: bool = False,
    keep_unsent: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Load the neighbours' latest variable-to-factor messages into `stack`.

    A neighbour that addressed nothing to this robot adds no rows; a neighbour that sent
    nothing this round keeps its rows; robots no longer neighbours lose theirs. With
    `forget_unaddressed` (Planning, whose robots address only the neighbours within reach) a
    neighbour that addressed others only loses its rows too: it holds no half of them any more.
    With `keep_unsent` (Information) a neighbour's rows for variables it no longer sends are kept
    (`InterRobotStack.receive`).
    Returns the deleted rows (variable, msg_eta, msg_lam).
    """
    d = stack.kind.dim
    parts = [(m, index) for m in messages if (index := m.addressed_to(robot_id)) is not None]
    if forget_unaddressed and len(parts) < len(messages):
        gone = {m.sender for m in messages} - {m.sender for m, _ in parts}
        neighbours = np.array([n for n in neighbours.tolist() if n not in gone], dtype=np.int64)
    if parts:
        neighbour = np.repeat([m.sender for m, _ in parts], [m.variables.shape[0] for m, _ in parts])
        variable = np.concatenate([m.variables for m, _ in parts])
        eta = np.concatenate([m.eta[i] for m, i in parts])
        lam = np.concatenate([_precisions_for(stack, m.lam[i]) for m, i in parts])
        if any(m.mean.shape[0] for m, _ in parts):
            mean = np.concatenate(
                [m.mean if m.mean.shape[0] else np.zeros((m.variables.shape[0], d)) for m, _ in parts]
            )
        else:  # a linear layer (Information) sends no means
            mean = np.zeros((len(variable), d))
    else:
        neighbour = variable = np.zeros(0, dtype=np.int64)
        eta, mean = np.zeros((0, d)), np.zeros((0, d))
        lam = np.zeros((0, d) if stack.kind.diagonal else (0, d, d))
    return stack.receive(neighbour, variable, eta, lam, mean, keep=neighbours, keep_unsent=keep_unsent)


def _precisions_for(stack: InterRobotStack, lam: np.ndarray) -> np.ndarray:
    """A message's precisions in the stack's form: diagonals, (n, d), for a diagonal kind, else
    whole, (n, d, d); a sender may have sent either."""
    diagonal = np.arange(stack.kind.dim)
    if stack.kind.diagonal:
        return lam if lam.ndim == 2 else lam[:, diagonal, diagonal]
    return lam if lam.ndim == 3 else full_precisions(lam)


def iterate_inter_together(layers, stacks: list[InterRobotStack]) -> None:
    """One GBP iteration of the layers of several robots (the robots of one process) whose
    factors shared with neighbours are `stacks`, one a layer (Information's consensus, Goal's
    diversity): their messages in one batched computation, then each layer's beliefs. Each
    layer ends as an iteration of its own would leave it, to the last bit."""
    counts = update_inter_together(stacks, [layer.beliefs for layer in layers])
    for layer, count in zip(layers, counts):
        layer.non_finite += count
        layer.beliefs = layer._beliefs()
