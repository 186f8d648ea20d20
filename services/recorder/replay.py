"""`leafbot replay`: a recording back onto the bus with its recorded timing.

`replay()` is the core: it walks a `Recording`, paces messages by their log (receive)
times divided by `rate`, and hands each (key, payload) to a `publish` callable, so it runs
without Zenoh in tests. `replay_command` wires it to a Zenoh session: one publisher per key,
reliable and blocking under congestion (nothing replayed is dropped), the recorded bytes
sent unchanged with the msgpack encoding. The keyboard pauses and resumes (space) and quits
(q) when stdin is a terminal.
"""

from __future__ import annotations

import logging
import math
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from .errors import RecorderError, UsageError
from .inspect import attempts as recorded_attempts
from .reading import Recording, parse_time

log = logging.getLogger("leafbot.replay")


class Remapper:
    """Rewrites key prefixes: ``FROM=TO`` maps ``FROM`` and ``FROM/...`` to ``TO/...``."""

    def __init__(self, rules: Iterable[str] = ()) -> None:
        import zenoh

        self.rules: list[tuple[str, str]] = []
        for rule in rules:
            src, sep, dst = rule.partition("=")
            src, dst = src.strip().rstrip("/"), dst.strip().rstrip("/")
            if not sep or not src or not dst or "*" in src or "*" in dst:
                raise UsageError(
                    f"--remap {rule!r}: expected FROM=TO with key prefixes and no wildcards, "
                    "e.g. leafbot/r1=leafbot/r2"
                )
            for part in (src, dst):
                try:
                    zenoh.KeyExpr(part)
                except zenoh.ZError as exc:
                    raise UsageError(f"--remap {rule!r}: {part!r} is not a key: {exc}") from exc
            self.rules.append((src, dst))
        self._cache: dict[str, str] = {}

    def __call__(self, key: str) -> str:
        out = self._cache.get(key)
        if out is None:
            out = key
            for src, dst in self.rules:
                if key == src or key.startswith(src + "/"):
                    out = dst + key[len(src) :]
                    break
            self._cache[key] = out
        return out


class PauseControl:
    """Pause, resume and quit, from any thread (the keyboard's or a test's)."""

    def __init__(self) -> None:
        self._running = threading.Event()
        self._running.set()
        self.quit = threading.Event()

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def toggle(self) -> None:
        (self._running.clear if self._running.is_set() else self._running.set)()

    def pause(self) -> None:
        self._running.clear()

    def resume(self) -> None:
        self._running.set()

    def wait_running(self, timeout_s: float) -> bool:
        return self._running.wait(timeout_s)


@dataclass
class ReplayOptions:
    rate: float = 1.0  # math.inf: as fast as possible
    loop: bool = False
    start: str | None = None  # seconds from the first message, or UNIX ns
    end: str | None = None
    keys: list[str] = field(default_factory=list)
    exclude: list[str] = field(default_factory=list)
    remap: list[str] = field(default_factory=list)
    attempt: str | None = None  # "N" (the Nth attempt in the file) or "T.N" (trial T)


@dataclass
class ReplayStats:
    messages: int = 0
    bytes: int = 0
    span_s: float = 0.0  # recorded time covered
    wall_s: float = 0.0  # time spent replaying (pauses excluded)
    loops: int = 0
    per_key: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def speed(self) -> float:
        """Recorded seconds replayed per wall second."""
        return self.span_s / self.wall_s if self.wall_s > 0 else math.inf


def attempt_range(path: str | Path, which: str) -> tuple[int, int, dict[str, str]]:
    """(start_ns, end_ns, entry) of attempt `which`: ``N`` (Nth in the file) or ``T.N``."""
    entries = recorded_attempts(path)
    if not entries:
        raise UsageError(f"{path} holds no attempt metadata (recorded without an orchestrator?)")
    trial, _, number = which.rpartition(".")
    try:
        n = int(number)
        t = int(trial) if trial else None
    except ValueError as exc:
        raise UsageError(f"--attempt {which!r}: expected N or TRIAL.N") from exc
    if t is None:
        if not 1 <= n <= len(entries):
            raise UsageError(f"--attempt {n}: the file holds attempts 1..{len(entries)}")
        e = entries[n - 1]
    else:
        found = [e for e in entries if e.get("trial") == str(t) and e.get("attempt") == str(n)]
        if not found:
            raise UsageError(f"--attempt {which}: no attempt {n} of trial {t} in {path}")
        e = found[0]
    return int(e["start_ns"]), int(e["end_ns"]), e


_END = object()


def prefetched(items: Iterable, depth: int = 64) -> Iterator:
    """`items` produced on a thread `depth` ahead, so reading and decompressing (which
    release the GIL) overlap with publishing. Errors are re-raised in the consumer."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(_END)
        except BaseException as exc:  # handed to the consumer, which raises it
            q.put(exc)

    t = threading.Thread(target=produce, name="replay-read", daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        t.join(timeout=5)


def _first_log_time(rec: Recording) -> int | None:
    for r in rec.messages():
        return r.log_time_ns
    return None


def replay(
    path: str | Path,
    publish: Callable[[str, bytes], None],
    options: ReplayOptions | None = None,
    *,
    control: PauseControl | None = None,
    progress: Callable[[ReplayStats, float, float, bool], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> ReplayStats:
    """Publish the selected messages of `path` with their recorded timing over `rate`.

    `progress(stats, position_s, total_s, paused)` is called about 10 times a second.
    """
    opts = options or ReplayOptions()
    if not opts.rate > 0:
        raise UsageError(f"--rate must be > 0, got {opts.rate}")
    control = control or PauseControl()
    remap = Remapper(opts.remap)
    stats = ReplayStats()
    with Recording(path) as rec:
        first = _first_log_time(rec)
        if first is None:
            stats.warnings.append(f"{path}: no messages")
            return stats
        t0 = parse_time(opts.start, first) if opts.start else first
        t1 = parse_time(opts.end, first) if opts.end else None
        if opts.attempt is not None:
            a0, a1, _ = attempt_range(path, opts.attempt)
            t0, t1 = max(t0, a0), a1 if t1 is None else min(t1, a1)
        if t1 is not None and t1 < t0:
            raise UsageError("the time range is empty (--end before --start)")
        total_s = ((t1 if t1 is not None else _last_time(rec, first)) - t0) / 1e9
        wall_used = 0.0
        while True:
            seg_wall0 = clock()
            anchor_wall, anchor_t = seg_wall0, None
            last_progress = 0.0
            last_t = t0
            # (past a corrupt chunk: its messages are missing from the replay, and said)
            chosen = rec.messages(opts.keys, opts.exclude, t0, t1, skip_corrupt=True)
            for m in prefetched(chosen):
                if anchor_t is None:
                    anchor_t = t0
                if control.quit.is_set():
                    break
                if control.paused:
                    paused_at = clock()
                    while not control.wait_running(0.1):
                        if progress is not None:
                            progress(stats, (last_t - t0) / 1e9, total_s, True)
                        if control.quit.is_set():
                            break
                    anchor_wall += clock() - paused_at  # the pause does not count
                    seg_wall0 += clock() - paused_at
                    if control.quit.is_set():
                        break
                if math.isfinite(opts.rate):
                    due = anchor_wall + (m.log_time_ns - anchor_t) / 1e9 / opts.rate
                    delay = due - clock()
                    if delay > 0:
                        sleep(delay)
                publish(remap(m.key), m.data)
                stats.messages += 1
                stats.bytes += len(m.data)
                stats.per_key[m.key] = stats.per_key.get(m.key, 0) + 1
                last_t = m.log_time_ns
                now = clock()
                if progress is not None and now - last_progress >= 0.1:
                    last_progress = now
                    progress(stats, (last_t - t0) / 1e9, total_s, False)
            stats.span_s += (last_t - t0) / 1e9
            wall_used += clock() - seg_wall0
            stats.loops += 1
            if stats.loops == 1:
                stats.warnings.extend(f"warning: skipped {e}" for e in rec.skipped)
                if rec.damage is not None:
                    stats.warnings.append(f"warning: {rec.damage}")
            if not opts.loop or control.quit.is_set() or stats.messages == 0:
                break
        stats.wall_s = wall_used
    if progress is not None:
        progress(stats, stats.span_s / max(stats.loops, 1), total_s, False)
    return stats


def _last_time(rec: Recording, first: int) -> int:
    """The last log time: from the summary when the file has one, else by reading it."""
    from .inspect import info

    try:
        end = info(rec.path)["end_ns"]
    except RecorderError:
        end = None
    return int(end) if end is not None else first


class Keyboard:
    """Space pauses/resumes, q quits: reads a terminal's keys in cbreak mode on a thread."""

    def __init__(self, control: PauseControl) -> None:
        self.control = control
        self._old = None
        self._fd = sys.stdin.fileno()

    def __enter__(self) -> Keyboard:
        import termios
        import tty

        self._old = termios.tcgetattr(self._fd)
        tty.setcbreak(self._fd)
        threading.Thread(target=self._read, name="replay-keys", daemon=True).start()
        return self

    def _read(self) -> None:
        import select

        while not self.control.quit.is_set():
            ready, _, _ = select.select([self._fd], [], [], 0.2)
            if not ready:
                continue
            ch = sys.stdin.read(1)
            if ch == " ":
                self.control.toggle()
            elif ch in ("q", "Q", "\x03"):
                self.control.quit.set()
                self.control.resume()

    def __exit__(self, *exc: object) -> None:
        import termios

        if self._old is not None:
            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._old)


def progress_printer(stream=sys.stderr) -> Callable[[ReplayStats, float, float, bool], None]:
    def show(stats: ReplayStats, pos_s: float, total_s: float, paused: bool) -> None:
        pct = 100.0 * pos_s / total_s if total_s > 0 else 100.0
        width = 30
        filled = int(width * min(pct, 100.0) / 100)
        bar = "#" * filled + "-" * (width - filled)
        state = "  [paused: space resumes]" if paused else ""
        stream.write(
            f"\r[{bar}] {pos_s:7.1f}/{total_s:.1f} s {pct:5.1f}%  "
            f"{stats.messages} msgs  {stats.bytes / 1e6:8.1f} MB{state}   "
        )
        stream.flush()

    return show


def _declare_ahead(
    path: str, opts: ReplayOptions, publish, publishers: dict, settle_s: float = 3.0
):
    """Declare every replayed key's publisher first and give Zenoh up to `settle_s` to match
    them with the subscribers already there, so the first messages are not sent to no one;
    say which keys no subscriber matched by then (they are replayed all the same). A key
    nobody subscribes to makes every replay of it start `settle_s` late."""
    from .inspect import info
    from .reading import KeyFilter

    try:
        topics = [c["topic"] for c in info(path)["channels"]]
    except RecorderError:
        return  # replay() reports the file's problem
    accept, remap = KeyFilter(opts.keys, opts.exclude), Remapper(opts.remap)
    for topic in topics:
        if accept(topic):
            publish(remap(topic), None)
    live = {key: p for key, p in publishers.items() if p is not None}  # (keys Zenoh took)
    deadline = time.monotonic() + settle_s
    while time.monotonic() < deadline:
        if all(p.matching_status.matching for p in live.values()):
            return
        time.sleep(0.02)
    alone = sorted(key for key, p in live.items() if not p.matching_status.matching)
    log.warning(
        "no subscriber matched %d of %d replayed keys after %.1f s (%s): their first "
        "messages may reach no one",
        len(alone),
        len(live),
        settle_s,
        ", ".join(alone[:4]) + (", ..." if len(alone) > 4 else ""),
    )


def replay_command(args) -> int:
    """`leafbot replay FILE ...` (args from leafbot.commands.recording)."""
    import zenoh

    from leafbot.cli import load_config
    from leafbot.runtime import setup_logging, zenoh_settings
    from leafbot.schemas import ENCODING
    from leafbot.services.bus import Bus, BusError

    cfg = load_config(args)
    setup_logging(cfg.log_level, "replay")
    opts = ReplayOptions(
        rate=math.inf if args.max_speed else args.rate,
        loop=args.loop,
        start=args.start,
        end=args.end,
        keys=list(args.keys or []),
        exclude=list(args.exclude or []),
        remap=list(args.remap or []),
        attempt=args.attempt,
    )
    control = PauseControl()
    interactive = sys.stdin.isatty()
    try:
        bus = Bus.open(zenoh_settings(cfg), cfg.robot, "replay")
    except BusError as exc:
        print(f"leafbot replay: {exc}", file=sys.stderr)
        return 2
    publishers: dict[str, zenoh.Publisher | None] = {}

    def publish(key: str, payload: bytes | None) -> None:
        if key not in publishers:
            try:
                publishers[key] = bus.session.declare_publisher(
                    key, encoding=ENCODING, congestion_control=zenoh.CongestionControl.BLOCK
                )
            except zenoh.ZError as exc:  # a recorded topic that is no Zenoh key: not sent
                print(f"leafbot replay: skipping {key!r}, not a Zenoh key: {exc}", file=sys.stderr)
                publishers[key] = None
        pub = publishers[key]
        if pub is not None and payload is not None:
            pub.put(payload)

    if interactive:
        print("replay: space pauses and resumes, q quits", file=sys.stderr)
    try:
        with bus:
            bus.declare_alive()
            _declare_ahead(args.file, opts, publish, publishers)
            if interactive:
                with Keyboard(control):
                    stats = replay(
                        args.file, publish, opts, control=control, progress=progress_printer()
                    )
            else:
                stats = replay(
                    args.file,
                    publish,
                    opts,
                    control=control,
                    progress=progress_printer() if not args.quiet else None,
                )
            # Closing right after the last put lost that message (a 0.8 MB frame) in 1 of 40
            # replays on a loaded machine: it never reached a subscriber. Zenoh has no
            # flush; the session stays open a while, so the router reads it first. (A
            # likely cause, not proven: a socket closed with unread data resets the
            # connection, and the router loses what it had not read yet.)
            time.sleep(max(0.0, args.linger))
            for p in publishers.values():
                if p is not None:
                    p.undeclare()
    except RecorderError as exc:
        print(f"\nleafbot replay: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\nleafbot replay: interrupted", file=sys.stderr)
        return 130
    print(file=sys.stderr)
    for w in stats.warnings:
        print(w, file=sys.stderr)
    print(
        f"replayed {stats.messages} messages ({stats.bytes / 1e6:.1f} MB) on "
        f"{len(stats.per_key)} keys: {stats.span_s:.1f} s recorded in {stats.wall_s:.1f} s "
        f"({stats.speed:.1f}x)",
        file=sys.stderr,
    )
    return 0
