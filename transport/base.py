"""The Transport protocol: publish bytes on a key, subscribe to a key expression, presence.

It is the shape of Zenoh's publish/subscribe, so the in-memory and the Zenoh transports are
interchangeable: a callback receives (key, payload) and must only hand the payload over. A
`remote_only` subscription hears only what other transports publish (Zenoh: other sessions,
that is other processes), for a subscriber that keeps what its own process publishes itself.
"""

from __future__ import annotations

from typing import Callable, Protocol

Callback = Callable[[str, bytes], None]


class Subscription(Protocol):
    def undeclare(self) -> None: ...


class Transport(Protocol):
    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key_expr: str, callback: Callback, remote_only: bool = False) -> Subscription: ...

    def heard_elsewhere(self, key: str) -> bool:
        """Whether a subscriber of another transport (Zenoh: another session) matches `key`."""
        ...

    def close(self) -> None: ...
