"""Zenoh transport: the Transport protocol over one Zenoh session per OS process.

Topology: the launching process opens a router session (`open_router`) as hub; robot processes
open client sessions to it (`open_client`). Multicast and gossip scouting are off, so nothing is
discovered or listened on beyond the endpoints given; so is the scouting delay, which would
otherwise hold a router's open for half a second. A reliable message that cannot be pushed
onto a link for Zenoh's `block/wait_before_close` (5 s, kept: a longer wait also holds a
router's close, which gives up after 10 s, and a sender into a router that is gone) closes that
link, and with it every message in flight, which a lockstep run would wait for for ever. So the
robots' code never holds the GIL for long (the compiled kernels release it), and a link that
closes all the same is reported (`watch_links`) so that the run fails saying so.

Zenoh runs its handlers on its own threads. Here a handler only appends (key, payload) to an
inbox and wakes the asyncio loop the transport was made for; every user callback (data or
presence) runs on that loop's thread, so code such as the Mailroom needs no locks. An actor that
waits for messages awaits `arrived()` instead of polling.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import zenoh

from .base import Callback

PresenceCallback = Callable[[str], None]

_log = logging.getLogger(__name__)


class TransportError(RuntimeError):
    """A session could not be opened or used; the message says which endpoint and what to do."""


def _config(mode: str, settings: dict[str, Any]) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("scouting/delay", "0")
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    return config


@dataclass(frozen=True)
class TlsFiles:
    """PEM files of one end of a TLS link: the swarm's authority, this end's certificate and key."""

    ca: Path
    certificate: Path
    key: Path

    def settings(self, end: str) -> dict[str, Any]:
        """Zenoh settings for TLS with client certificates; `end` is "listen" or "connect"."""
        return {
            "transport/link/tls/root_ca_certificate": str(self.ca),
            f"transport/link/tls/{end}_certificate": str(self.certificate),
            f"transport/link/tls/{end}_private_key": str(self.key),
            "transport/link/tls/enable_mtls": True,
        }


def access_control(publishers: dict[str, list[str]], listeners: list[str], everything: str) -> dict[str, Any]:
    """Zenoh access control for the hub: the client whose certificate has common name `name`
    may publish (put, liveliness token) only on `publishers[name]`; every one of them and of
    `listeners` may subscribe to and receive `everything`. The rest is denied."""
    rules = [
        {"id": "listen", "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "flows": ["ingress"], "permission": "allow", "key_exprs": [everything]},
        {"id": "deliver", "messages": ["put", "delete", "liveliness_token", "reply", "query", "liveliness_query",
                                       "declare_subscriber", "declare_liveliness_subscriber"],
         "flows": ["egress"], "permission": "allow", "key_exprs": [everything]},
    ]
    subjects = [{"id": "listeners", "cert_common_names": sorted(set(publishers) | set(listeners))}]
    policies = [{"rules": ["listen", "deliver"], "subjects": ["listeners"]}]
    for index, (name, keys) in enumerate(sorted(publishers.items())):
        rules.append({"id": f"publish-{index}", "messages": ["put", "liveliness_token"], "flows": ["ingress"],
                      "permission": "allow", "key_exprs": keys})
        subjects.append({"id": f"publisher-{index}", "cert_common_names": [name]})
        policies.append({"rules": [f"publish-{index}"], "subjects": [f"publisher-{index}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


class TlsEndpointError(ValueError):
    """An endpoint whose protocol does not fit: tls/ needs certificates, certificates need tls/."""


def check_tls_endpoint(endpoint: str, tls: bool) -> str:
    """`endpoint`, if its protocol fits: tls/ with certificates, anything else without; else a
    TlsEndpointError that says which to change."""
    secure = endpoint.startswith("tls/")
    if tls and not secure:
        raise TlsEndpointError(f"{endpoint} is not a tls/ endpoint: with --tls, use e.g. tls/127.0.0.1:7447")
    if secure and not tls:
        raise TlsEndpointError(f"{endpoint} is a tls/ endpoint: give the certificates with --tls DIR (see `gbpswarm certs --help`)")
    return endpoint


def open_router(
    listen: str = "tcp/127.0.0.1:0", tls: TlsFiles | None = None, access: dict[str, Any] | None = None
) -> tuple[zenoh.Session, str]:
    """Open the hub session, listening only on `listen`; return it and the endpoint it listens on.

    Port 0 lets the system pick a free port (no race with other processes); the port actually
    bound is read back from the router's admin space, which is enabled read-only for that.
    With `tls`, clients must show a certificate of the same authority, and `access` (see
    `access_control`) says what each may publish.
    """
    check_tls_endpoint(listen, tls is not None)
    settings: dict[str, Any] = {"listen/endpoints": [listen], "adminspace/enabled": True}
    if tls is not None:
        settings.update(tls.settings("listen"))
    if access is not None:
        settings["access_control"] = access
    try:
        session = zenoh.open(_config("router", settings))
    except zenoh.ZError as error:
        raise TransportError(f"cannot listen on {listen} (port in use, bad address or unreadable certificate?): {error}") from error
    try:
        return session, _listening_endpoint(session)
    except BaseException:
        session.close()
        raise


def _listening_endpoint(session: zenoh.Session) -> str:
    for reply in session.get(f"@/{session.zid()}/router", timeout=5.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())["locators"][0]
    raise TransportError("the router session did not report the endpoint it listens on")


def check_endpoint(text: str) -> str:
    """`text` if Zenoh reads it as an endpoint, else a ValueError that shows the form."""
    try:
        zenoh.Config().insert_json5("connect/endpoints", json.dumps([text]))
    except zenoh.ZError:
        raise ValueError(f"{text!r} is not a Zenoh endpoint: the form is <protocol>/<address>, e.g. tcp/127.0.0.1:7447") from None
    return text


def open_client(connect: str, tls: TlsFiles | None = None) -> zenoh.Session:
    """Open a client session to the router at `connect`; fails at once if no router is there,
    or, with `tls`, if the router refuses this end's certificate or shows one of another authority."""
    check_tls_endpoint(connect, tls is not None)
    settings: dict[str, Any] = {"connect/endpoints": [connect]}
    if tls is not None:
        settings.update(tls.settings("connect"))
    try:
        return zenoh.open(_config("client", settings))
    except zenoh.ZError as error:
        raise TransportError(
            f"no Zenoh router reachable at {connect}: start the swarm (its router) first, check the address"
            f"{' or the certificates' if tls else ''} ({error})"
        ) from error


class ZenohSubscription:
    """A data or presence subscription; samples still queued when it is undeclared are dropped."""

    def __init__(self, transport: "ZenohTransport", dispatch: Callable[[str, Any], None]):
        self.transport = transport
        self.dispatch = dispatch
        self.active = True
        self.subscriber: zenoh.Subscriber | zenoh.TransportEventsListener | None = None

    def undeclare(self) -> None:
        if not self.active:
            return
        self.active = False
        self.transport._forget(self)
        if self.subscriber is not None:
            self.subscriber.undeclare()


class PresenceToken:
    """A liveliness token: watchers see it join now and leave when undeclared or its process dies."""

    def __init__(self, transport: "ZenohTransport", token: zenoh.LivelinessToken):
        self.transport = transport
        self.token = token
        self.active = True

    def undeclare(self) -> None:
        if not self.active:
            return
        self.active = False
        self.transport._forget(self)
        self.token.undeclare()


class ZenohTransport:
    """The Transport protocol over one Zenoh session, delivering to callbacks on one asyncio loop.

    Use it from the loop's thread. Publishing uses reliable delivery with blocking congestion
    control: the radio model, not the transport, decides which messages are lost.
    """

    def __init__(
        self,
        session: zenoh.Session,
        *,
        loop: asyncio.AbstractEventLoop | None = None,
        owns_session: bool = True,
    ):
        self.session = session
        self.owns_session = owns_session
        self.callback_errors = 0
        self._loop = loop if loop is not None else asyncio.get_running_loop()
        self._inbox: deque[tuple[ZenohSubscription, str, Any]] = deque()
        self._wake_pending = False
        self._arrival = asyncio.Event()
        self._publishers: dict[tuple[str, bool], zenoh.Publisher] = {}
        self._declared: set[ZenohSubscription | PresenceToken] = set()
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def _forget(self, declared: ZenohSubscription | PresenceToken) -> None:
        self._declared.discard(declared)

    def _check_open(self) -> None:
        if self._closed:
            raise TransportError("the Zenoh transport is closed")

    def _publisher(self, key: str, elsewhere: bool = False) -> zenoh.Publisher:
        """One publisher per key, declared on first use: a publisher's put is cheaper than
        session.put. `elsewhere`: one whose allowed destination is other sessions only (Zenoh's
        REMOTE), so that its matching status counts their subscribers alone."""
        publisher = self._publishers.get((key, elsewhere))
        if publisher is None:
            destination = {"allowed_destination": zenoh.Locality.REMOTE} if elsewhere else {}
            publisher = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK, **destination)
            self._publishers[(key, elsewhere)] = publisher
        return publisher

    def publish(self, key: str, payload: bytes) -> None:
        """Send bytes (or bytearray; Zenoh refuses memoryview) to every matching subscriber."""
        self._check_open()
        try:
            self._publisher(key).put(payload)
        except zenoh.ZError as error:
            raise TransportError(f"publishing on {key} failed: {error}") from error

    def heard_elsewhere(self, key: str) -> bool:
        """Whether a subscriber of another session (another process) matches `key`, as far as
        this session knows: a sender can wait for the other side's subscription to propagate
        instead of sleeping."""
        self._check_open()
        return self._publisher(key, elsewhere=True).matching_status.matching

    def subscribe(self, key_expr: str, callback: Callback, remote_only: bool = False) -> ZenohSubscription:
        """`remote_only`: what other sessions publish (Zenoh's allowed origin REMOTE); what this
        session publishes is then never sent back to it."""
        self._check_open()
        subscription = ZenohSubscription(self, callback)

        def on_sample(sample: zenoh.Sample) -> None:
            self._hand_over(subscription, str(sample.key_expr), sample.payload.to_bytes())

        origin = {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}
        subscription.subscriber = self.session.declare_subscriber(key_expr, on_sample, **origin)
        self._declared.add(subscription)
        return subscription

    def declare_presence(self, key: str) -> PresenceToken:
        self._check_open()
        token = PresenceToken(self, self.session.liveliness().declare_token(key))
        self._declared.add(token)
        return token

    def watch_presence(
        self, key_expr: str, on_join: PresenceCallback, on_leave: PresenceCallback
    ) -> ZenohSubscription:
        """Call on_join(key) for every token matching `key_expr`, those already declared included,
        and on_leave(key) when one is undeclared or its session closes or dies."""
        self._check_open()

        def dispatch(key: str, joined: bool) -> None:
            (on_join if joined else on_leave)(key)

        subscription = ZenohSubscription(self, dispatch)

        def on_sample(sample: zenoh.Sample) -> None:
            self._hand_over(subscription, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        liveliness = self.session.liveliness()
        subscription.subscriber = liveliness.declare_subscriber(key_expr, on_sample, history=True)
        self._declared.add(subscription)
        return subscription

    def watch_links(self, on_lost: Callable[[str], None]) -> ZenohSubscription:
        """Call on_lost(zid) when a link of this session to another one (a client's to its
        router) closes: whatever was in flight on it is lost, even if Zenoh opens it again."""
        self._check_open()
        subscription = ZenohSubscription(self, lambda key, _value: on_lost(key))

        def on_event(event: zenoh.TransportEvent) -> None:
            if event.kind == zenoh.SampleKind.DELETE:
                self._hand_over(subscription, str(event.transport.zid), None)

        subscription.subscriber = self.session.info.declare_transport_events_listener(on_event)
        self._declared.add(subscription)
        return subscription

    def _hand_over(self, subscription: ZenohSubscription, key: str, value: Any) -> None:
        """On a Zenoh thread: queue the sample and wake the loop, at most one wake-up pending."""
        if self._closed:
            return
        self._inbox.append((subscription, key, value))
        if not self._wake_pending:
            self._wake_pending = True
            try:
                self._loop.call_soon_threadsafe(self._drain)
            except RuntimeError:
                pass

    def _drain(self) -> None:
        """On the loop: run the callbacks of what is queued; later samples schedule a new drain."""
        self._wake_pending = False
        delivered = False
        for _ in range(len(self._inbox)):
            if self._closed:
                return
            subscription, key, value = self._inbox.popleft()
            if not subscription.active:
                continue
            delivered = True
            try:
                subscription.dispatch(key, value)
            except Exception:
                self.callback_errors += 1
                _log.exception("callback for %s raised", key)
        if delivered:
            self._signal_arrival()

    def _signal_arrival(self) -> None:
        event, self._arrival = self._arrival, asyncio.Event()
        event.set()

    async def arrived(self) -> None:
        """Return after the next batch of samples has been handed to callbacks, or on close.

        Check your condition, then await this with no other await in between, and no arrival
        is missed: callbacks run on this loop, so none can slip in between the two.
        """
        if not self._closed:
            await self._arrival.wait()

    def close(self) -> None:
        """Undeclare everything, close the session if this transport owns it, release waiters."""
        if self._closed:
            return
        self._closed = True
        self._inbox.clear()
        for declared in list(self._declared):
            declared.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._publishers.clear()
        if self.owns_session:
            self.session.close()
        self._release_waiters()

    def _release_waiters(self) -> None:
        try:
            on_loop = asyncio.get_running_loop() is self._loop
        except RuntimeError:
            on_loop = False
        if on_loop:
            self._signal_arrival()
            return
        try:
            self._loop.call_soon_threadsafe(self._signal_arrival)
        except RuntimeError:
            pass

    def __enter__(self) -> "ZenohTransport":
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    async def __aenter__(self) -> "ZenohTransport":
        return self

    async def __aexit__(self, *_exc: object) -> None:
        self.close()
