"""In-memory transport: robots of one process share a hub; delivery is immediate and in order.
Each transport of a hub stands for a process (a Zenoh session)."""

from __future__ import annotations

from dataclasses import dataclass, field

from .base import Callback
from .keys import matches


@dataclass
class MemorySubscription:
    hub: "MemoryHub"
    key_expr: str
    callback: Callback
    transport: "MemoryTransport"
    remote_only: bool

    def undeclare(self) -> None:
        if self in self.hub.subscriptions:
            self.hub.subscriptions.remove(self)


@dataclass
class MemoryHub:
    """What a Zenoh router is to sessions: every transport of the hub hears every publication."""

    subscriptions: list[MemorySubscription] = field(default_factory=list)

    def deliver(self, key: str, payload: bytes, origin: "MemoryTransport") -> None:
        """Hand a payload published through `origin` to every matching subscription, but to
        a `remote_only` one of `origin` itself."""
        for subscription in list(self.subscriptions):
            if subscription.remote_only and subscription.transport is origin:
                continue
            if matches(subscription.key_expr, key):
                subscription.callback(key, payload)


class MemoryTransport:
    """One participant of a MemoryHub."""

    def __init__(self, hub: MemoryHub):
        self.hub = hub
        self._own: list[MemorySubscription] = []

    def publish(self, key: str, payload: bytes) -> None:
        self.hub.deliver(key, bytes(payload), self)

    def heard_elsewhere(self, key: str) -> bool:
        return any(sub.transport is not self and matches(sub.key_expr, key) for sub in self.hub.subscriptions)

    def subscribe(self, key_expr: str, callback: Callback, remote_only: bool = False) -> MemorySubscription:
        subscription = MemorySubscription(self.hub, key_expr, callback, self, remote_only)
        self.hub.subscriptions.append(subscription)
        self._own.append(subscription)
        return subscription

    def close(self) -> None:
        for subscription in self._own:
            subscription.undeclare()
        self._own.clear()
