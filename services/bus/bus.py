"""Typed publish/subscribe, request/reply and liveliness over one Zenoh session.

A `Bus` belongs to one service of one robot: every key it touches is
``leafbot/<robot>/<suffix>``. Messages are encoded with `leafbot.schemas.encode`; a sample
that fails to decode is logged, counted in `Bus.stats`, and dropped, and the subscriber keeps
running. Handler exceptions are treated the same way: a bad message never kills a service.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import zenoh

from leafbot.schemas import ENCODING, DecodeError, Header, decode, encode, keys
from leafbot.schemas.messages import Message

from .errors import RequestError, RequestTimeout
from .session import ZenohSettings, open_session

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)
T = TypeVar("T")

log = logging.getLogger("leafbot.bus")

# A put that takes longer than this is logged: a publisher that blocks when congested waits
# while the link is full or down (until Zenoh closes the transport), and a service whose
# loop stalls there should say so.
SLOW_PUT_S = 0.5


@dataclass
class BusStats:
    """Counters a service reports: what it sent and received, and what it had to drop."""

    published: Counter[str] = field(default_factory=Counter)
    received: Counter[str] = field(default_factory=Counter)
    decode_errors: Counter[str] = field(default_factory=Counter)
    handler_errors: Counter[str] = field(default_factory=Counter)
    last_error: str = ""

    def total_decode_errors(self) -> int:
        return sum(self.decode_errors.values())


class TypedPublisher:
    """Publishes one message type on one key, numbering the headers it makes."""

    def __init__(self, bus: Bus, suffix: str, publisher: zenoh.Publisher) -> None:
        self._bus = bus
        self.key = bus.key(suffix)
        self._publisher = publisher
        self._seq = 0
        self._lock = threading.Lock()

    def header(self, frame_id: str = "", stamp_ns: int | None = None) -> Header:
        """A fresh header: the next sequence number, now (or `stamp_ns`), this service."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        return Header(
            stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns,
            seq=seq,
            frame_id=frame_id,
            source=self._bus.service,
        )

    def put(self, message: Message) -> None:
        self.put_bytes(encode(message))

    def put_bytes(self, payload: bytes) -> None:
        t0 = time.monotonic()
        self._publisher.put(payload, encoding=ENCODING)
        took_s = time.monotonic() - t0
        if took_s > SLOW_PUT_S:  # a blocking put waited on a full link: say so
            log.warning(
                "a put on %s waited %.1f s (%d bytes): the link is congested or down",
                self.key,
                took_s,
                len(payload),
            )
        self._bus.stats.published[self.key] += 1

    def close(self) -> None:
        self._publisher.undeclare()


class Bus:
    """One service's connection to the leafbot network (use as a context manager)."""

    def __init__(self, session: zenoh.Session, robot: str, service: str) -> None:
        keys.key(robot, "x")  # validates the robot id
        self.session = session
        self.robot = robot
        self.service = service
        self.stats = BusStats()
        self._entities: list[Any] = []
        # full key -> [handler, zenoh subscriber] of each typed subscription (for `renew`)
        self._typed_subs: dict[str, list[list[Any]]] = {}
        self._closed = False
        self._seq = 0
        self._seq_lock = threading.Lock()

    def header(self, frame_id: str = "") -> Header:
        """A header for a request this service sends (numbered per bus)."""
        with self._seq_lock:
            self._seq += 1
            seq = self._seq
        return Header(stamp_ns=time.time_ns(), seq=seq, frame_id=frame_id, source=self.service)

    @classmethod
    def open(cls, settings: ZenohSettings, robot: str, service: str) -> Bus:
        return cls(open_session(settings), robot, service)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except Exception as exc:  # already gone with the session
                log.debug("undeclare %r: %s", entity, exc)
        self._entities.clear()
        try:
            self.session.close()
        except Exception as exc:
            log.debug("session close: %s", exc)

    # --- keys -----------------------------------------------------------------------
    def key(self, suffix: str) -> str:
        return keys.key(self.robot, suffix)

    # --- publish / subscribe ----------------------------------------------------------
    def publisher(
        self,
        suffix: str,
        *,
        priority: zenoh.Priority | None = None,
        drop_when_congested: bool = False,
        express: bool = False,
    ) -> TypedPublisher:
        kwargs: dict[str, Any] = {
            "encoding": ENCODING,
            "congestion_control": (
                zenoh.CongestionControl.DROP
                if drop_when_congested
                else zenoh.CongestionControl.BLOCK
            ),
            "express": express,
        }
        if priority is not None:
            kwargs["priority"] = priority
        pub = self.session.declare_publisher(self.key(suffix), **kwargs)
        self._entities.append(pub)
        return TypedPublisher(self, suffix, pub)

    def subscribe(
        self,
        suffix: str,
        message_type: type[M],
        callback: Callable[[M], None],
    ) -> zenoh.Subscriber:
        """Call `callback(message)` for each valid message on ``leafbot/<robot>/<suffix>``.

        `suffix` may hold wildcards. Bad bytes and handler exceptions are logged and
        counted per key; the subscriber keeps running.
        """
        full = self.key(suffix)

        def on_sample(sample: zenoh.Sample) -> None:
            k = str(sample.key_expr)
            self.stats.received[k] += 1
            try:
                message = decode(sample.payload.to_bytes(), message_type, key=k)
            except DecodeError as exc:
                self._count_decode_error(k, exc)
                return
            try:
                callback(message)
            except Exception as exc:
                self.stats.handler_errors[k] += 1
                self.stats.last_error = f"{k}: {exc!r}"
                log.exception("%s: handler for %s failed", self.service, k)

        sub = self.session.declare_subscriber(full, on_sample)
        self._entities.append(sub)
        self._typed_subs.setdefault(full, []).append([on_sample, sub])
        return sub

    def renew(self, suffix: str) -> int:
        """Declare this bus's subscriptions on ``leafbot/<robot>/<suffix>`` afresh (undeclare,
        then declare with the same handler); the number renewed.

        For a subscription that has gone quiet although its publisher is alive: after a lost
        link came back, a laptop session's subscriber now and then got nothing more on one
        key while the session was back (perception's depth frames; a demo conductor's trial
        summary, which the laptop's recorder did get). A fresh declaration tells the router
        again."""
        renewed = 0
        for entry in self._typed_subs.get(self.key(suffix), []):
            on_sample, old = entry
            try:
                old.undeclare()
            except Exception as exc:  # already gone with its session: declare anew anyway
                log.debug("renew %s: undeclare: %s", suffix, exc)
            new = self.session.declare_subscriber(self.key(suffix), on_sample)
            self._entities = [new if e is old else e for e in self._entities]
            entry[1] = new
            renewed += 1
        return renewed

    def subscribe_raw(self, key_expr: str, callback: Callable[[zenoh.Sample], None]) -> Any:
        """Every sample on a full key expression, undecoded (the recorder's view)."""
        sub = self.session.declare_subscriber(key_expr, callback)
        self._entities.append(sub)
        return sub

    def _count_decode_error(self, key: str, exc: Exception) -> None:
        self.stats.decode_errors[key] += 1
        self.stats.last_error = str(exc)
        n = self.stats.decode_errors[key]
        # log the first few and then every hundredth, so garbage cannot flood the log
        if n <= 3 or n % 100 == 0:
            log.warning(
                "%s: dropped a bad message (%d on this key so far): %s", self.service, n, exc
            )

    # --- request / reply --------------------------------------------------------------
    def serve(
        self,
        suffix: str,
        request_type: type[M],
        handler: Callable[[M], Message],
    ) -> zenoh.Queryable:
        """Answer queries on a key with `handler(request) -> reply`.

        A request that fails to decode, or a handler that raises, gets an error reply naming
        the problem (and is counted), so the caller never waits for its timeout in vain.
        """
        full = self.key(suffix)

        def on_query(query: zenoh.Query) -> None:
            self.stats.received[full] += 1
            payload = query.payload
            try:
                if payload is None:
                    raise DecodeError(request_type.__name__, "the query carried no payload", full)
                request = decode(payload.to_bytes(), request_type, key=full)
            except DecodeError as exc:
                self._count_decode_error(full, exc)
                query.reply_err(str(exc))
                return
            try:
                reply = handler(request)
                data = encode(reply)  # a reply that does not encode is the handler's fault too
            except Exception as exc:
                self.stats.handler_errors[full] += 1
                self.stats.last_error = f"{full}: {exc!r}"
                log.exception("%s: handler for %s failed", self.service, full)
                query.reply_err(f"{self.service} failed to handle the request: {exc!r}")
                return
            query.reply(full, data, encoding=ENCODING)

        queryable = self.session.declare_queryable(full, on_query)
        self._entities.append(queryable)
        return queryable

    def request(
        self, suffix: str, request: Message, reply_type: type[R], timeout_s: float = 2.0
    ) -> R:
        """Send `request` to the queryable on a key and return its decoded reply.

        Raises `RequestTimeout` when nothing answers in time and `RequestError` for an error
        reply or a reply that does not decode.
        """
        full = self.key(suffix)
        replies = self.session.get(full, payload=encode(request), timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                try:
                    return decode(reply.ok.payload.to_bytes(), reply_type, key=full)
                except DecodeError as exc:
                    raise RequestError(full, str(exc)) from exc
            err = reply.err
            text = err.payload.to_string() if err is not None else "unknown error"
            if text == "Timeout":  # Zenoh's own answer to a query nobody answered in time
                raise RequestTimeout(full, f"no reply within {timeout_s:.2f} s (Timeout)")
            raise RequestError(full, text)
        raise RequestTimeout(full, f"no reply within {timeout_s:.2f} s (is the service running?)")

    # --- liveliness -------------------------------------------------------------------
    def declare_alive(self) -> zenoh.LivelinessToken:
        """Declare this service's liveliness token ``leafbot/<robot>/alive/<service>``."""
        token = self.session.liveliness().declare_token(keys.alive_key(self.robot, self.service))
        self._entities.append(token)
        return token

    def watch_alive(
        self, callback: Callable[[str, bool], None], reconcile_s: float = 1.0
    ) -> AliveWatcher:
        """Call `callback(service, alive)` for every service of this robot that appears or goes.

        Services already alive are reported at once (liveliness history). A token declared
        while the subscriber itself is being declared can be missed by the history query
        (seen with a router between clients), so every `reconcile_s` the watcher also asks
        for the live tokens and reports any it has not seen. Each change is reported once.
        """
        watcher = AliveWatcher(self, callback, reconcile_s)
        self._entities.append(watcher)
        return watcher


class AliveWatcher:
    """The state behind `Bus.watch_alive`: which services are alive, reported on change."""

    def __init__(self, bus: Bus, callback: Callable[[str, bool], None], reconcile_s: float) -> None:
        self._bus = bus
        self._callback = callback
        self._prefix = keys.key(bus.robot, keys.ALIVE) + "/"
        self._lock = threading.RLock()
        self._alive: dict[str, bool] = {}
        self._events: Counter[str] = Counter()  # subscriber samples per service
        self._stop = threading.Event()
        self._sub = bus.session.liveliness().declare_subscriber(
            self._prefix + "*", self._on_sample, history=True
        )
        self._thread: threading.Thread | None = None
        if reconcile_s > 0:
            self._thread = threading.Thread(
                target=self._reconcile_loop, args=(reconcile_s,), daemon=True, name="alive-watch"
            )
            self._thread.start()

    def alive(self) -> set[str]:
        with self._lock:
            return {name for name, up in self._alive.items() if up}

    def _report(self, name: str, up: bool) -> None:
        # called with the lock held, so reports keep their order
        if self._alive.get(name) == up:
            return
        self._alive[name] = up
        try:
            self._callback(name, up)
        except Exception as exc:
            log.warning("liveliness callback for %s failed: %s", name, exc)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr)[len(self._prefix) :]
        with self._lock:
            self._events[name] += 1
            self._report(name, sample.kind == zenoh.SampleKind.PUT)

    def _reconcile_loop(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            try:
                self.reconcile()
            except Exception as exc:  # the session closing under us, a lost router
                if self._stop.is_set():
                    return
                log.debug("liveliness reconcile: %s", exc)

    def reconcile(self, timeout_s: float = 1.0) -> None:
        """Report tokens that are alive but were never reported (no sample raced the ask)."""
        with self._lock:
            before = dict(self._events)
        found: set[str] = set()
        for reply in self._bus.session.liveliness().get(self._prefix + "*", timeout=timeout_s):
            if reply.ok is not None:
                found.add(str(reply.ok.key_expr)[len(self._prefix) :])
        with self._lock:
            alive = {name for name, up in self._alive.items() if up}
            if found != alive:
                log.debug("liveliness: tokens %s, reported alive %s", sorted(found), sorted(alive))
            for name in sorted(found):
                if self._events[name] == before.get(name, 0) and not self._alive.get(name):
                    self._report(name, True)

    def undeclare(self) -> None:
        self._stop.set()
        self._sub.undeclare()


class RecentAnswers(Generic[T]):
    """What a service answered to its last `size` commands of a kind that must not be done
    twice, by command id: a requester that got no reply sends the same command again (the
    orchestrator's request retries), and the repeat gets the first answer. Not locked: the
    service calls it under the lock that orders its commands."""

    def __init__(self, size: int = 32) -> None:
        self._size = size
        self._answers: OrderedDict[str, T] = OrderedDict()

    def get(self, command_id: str) -> T | None:
        return self._answers.get(command_id) if command_id else None

    def put(self, command_id: str, answer: T) -> None:
        if not command_id:
            return
        self._answers[command_id] = answer
        while len(self._answers) > self._size:
            self._answers.popitem(last=False)


class Latest(Generic[T]):
    """The latest value of something that arrives on another thread, and a way to wait for it."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._value: T | None = None
        self._count = 0

    def set(self, value: T) -> None:
        with self._cond:
            self._value = value
            self._count += 1
            self._cond.notify_all()

    def get(self) -> T | None:
        with self._cond:
            return self._value

    @property
    def count(self) -> int:
        with self._cond:
            return self._count

    def wait_for(
        self, predicate: Callable[[T], bool], timeout_s: float, stop: threading.Event | None = None
    ) -> T | None:
        """The first value (current or future) satisfying `predicate`, or None on timeout/stop."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._value is not None and predicate(self._value):
                    return self._value
                left = deadline - time.monotonic()
                if left <= 0 or (stop is not None and stop.is_set()):
                    return None
                self._cond.wait(min(left, 0.05))
