"""`leafbot trial`: start, pause, resume, e-stop or reset a trial from a terminal.

The orchestrator runs a trial only when told so on `orchestrator/cmd` (the demo tells it
itself). With the services started by hand or by docker-compose this is the operator's
way to do it: `leafbot trial start` sends the start, prints each transition of the trial
as it comes (`orchestrator/events`) and, when the trial ends, its summary
(`orchestrator/trial`, the robot's own counts) as JSON on stdout; Ctrl-C while it follows
sends an e-stop. The other kinds send their command and print the orchestrator's answer.

Exit codes: 0 accepted (and, when following, the trial ended without a fault); 1 refused,
an error reply, or the followed trial ended in a fault, an e-stop or a reset, or did not
end within --timeout-s; 2 no session could be opened (within 5 s) or no orchestrator
answered; 130 Ctrl-C (after a start: with the e-stop sent).
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import threading
import time
import uuid
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from leafbot.schemas.messages import OrchestratorReply, TrialEvent, TrialSummary

Say = Callable[[str], None]

KINDS = ("start", "pause", "resume", "estop", "reset")
ACCEPTED, REFUSED, NO_ORCHESTRATOR, INTERRUPTED = 0, 1, 2, 130
#: How long opening the session may try to reach the router (s).
OPEN_TIMEOUT_S = 5.0


def register(subparsers: argparse._SubParsersAction, mcap_subparsers: object) -> None:
    from leafbot.cli import _config_args

    p = subparsers.add_parser(
        "trial", help="start, pause, resume, e-stop or reset the orchestrator's trial"
    )
    p.add_argument("kind", choices=KINDS, help="the command to send")
    _config_args(p)
    p.add_argument("--trial", type=int, default=1, help="the trial's number (start; default 1)")
    p.add_argument(
        "--no-follow",
        action="store_true",
        help="start: return once the orchestrator accepts, without following the trial",
    )
    p.add_argument(
        "--timeout-s",
        type=float,
        default=1800.0,
        help="start: stop following after this long (default 1800; the trial goes on)",
    )
    p.set_defaults(func=run)


def ended_badly(ended_because: str) -> bool:
    """Whether a trial that ended so ended in a fault or an e-stop."""
    why = ended_because.lower()
    return why.startswith("fault") or "e-stop" in why or "estop" in why


def run(args: argparse.Namespace) -> int:
    from leafbot.cli import load_config
    from leafbot.config import ConfigError
    from leafbot.runtime import zenoh_settings
    from leafbot.schemas import keys
    from leafbot.schemas.messages import (
        OrchestratorCommand,
        OrchestratorReply,
        TrialEvent,
        TrialSummary,
    )
    from leafbot.services.bus import Bus, BusError
    from leafbot.services.bus.errors import RequestTimeout

    def say(msg: str) -> None:
        print(f"leafbot trial: {msg}", file=sys.stderr, flush=True)

    try:
        cfg = load_config(args)
        # (the laptop's client config reconnects for ever: a command gives up instead)
        bus = Bus.open(zenoh_settings(cfg, OPEN_TIMEOUT_S), cfg.robot, "trial")
    except (ConfigError, BusError, ValueError) as exc:
        say(str(exc))
        return NO_ORCHESTRATOR
    events: queue.SimpleQueue[TrialEvent] = queue.SimpleQueue()
    summaries: queue.SimpleQueue[TrialSummary] = queue.SimpleQueue()
    follow = args.kind == "start" and not args.no_follow
    ended = threading.Event()  # the followed trial's end is known: Ctrl-C stops nothing

    def send(kind: str) -> OrchestratorReply:
        cmd = OrchestratorCommand(
            header=bus.header("base"),
            command_id=uuid.uuid4().hex[:8],
            kind=kind,  # type: ignore[arg-type]
            trial=args.trial if kind == "start" else 0,
        )
        return bus.request(keys.ORCHESTRATOR_CMD, cmd, OrchestratorReply, timeout_s=5.0)

    try:
        if follow:  # (before the start goes out: not one transition missed)
            bus.subscribe(keys.ORCHESTRATOR_EVENTS, TrialEvent, events.put)
            bus.subscribe(keys.ORCHESTRATOR_TRIAL, TrialSummary, summaries.put)
        try:
            try:
                reply = send(args.kind)
            except RequestTimeout as exc:
                say(f"no orchestrator answered on {bus.key(keys.ORCHESTRATOR_CMD)}: {exc}")
                return NO_ORCHESTRATOR
            except BusError as exc:
                say(f"the orchestrator answered with an error: {exc}")
                return REFUSED
            if not reply.accepted:
                say(f"{args.kind} refused: {reply.reason}")
                return REFUSED
            if args.kind == "start":
                say(f"trial {args.trial} started (robot {cfg.robot})")
            else:
                say(f"{args.kind} accepted (robot {cfg.robot})")
            if not follow:
                return ACCEPTED
            return _follow(args.trial, args.timeout_s, events, summaries, say, ended)
        except KeyboardInterrupt:
            if args.kind == "start" and not ended.is_set():
                # a start that went out (or may have): the trial it began is stopped
                estop = threading.Thread(target=lambda: _try(send, "estop", say), daemon=True)
                estop.start()  # (the e-stop goes out at once; a second Ctrl-C does not hold it)
                estop.join(6.0)
            return INTERRUPTED
    finally:
        bus.close()


def _try(send: Callable[[str], OrchestratorReply], kind: str, say: Say) -> None:
    try:
        reply = send(kind)
        say(f"{kind}: {'accepted' if reply.accepted else 'refused: ' + reply.reason}")
    except Exception as exc:  # the bus may be closing: say so, do not raise in a thread
        say(f"{kind} not sent: {exc}")


def _follow(
    trial: int,
    timeout_s: float,
    events: queue.SimpleQueue[TrialEvent],
    summaries: queue.SimpleQueue[TrialSummary],
    say: Say,
    ended: threading.Event,
) -> int:
    """Print the trial's transitions until its summary comes (or an e-stop or a reset ends
    it; an e-stop's summary, which the orchestrator sends as it stops, is printed if it
    comes within a second); its exit code. `ended` is set once the end is known."""
    import msgspec

    deadline = time.monotonic() + timeout_s
    while True:
        stopped = _stopped(_print_events(trial, events))
        if stopped:
            ended.set()
            if stopped.startswith("e-stop"):
                s = _summary_of(trial, summaries, wait_s=1.0)
                if s is not None:
                    print(json.dumps(msgspec.to_builtins(s), indent=2), flush=True)
            say(f"trial {trial} ended: {stopped}")
            return REFUSED
        try:
            s = summaries.get(timeout=0.2)
        except queue.Empty:
            if time.monotonic() > deadline:
                say(f"trial {trial} did not end within {timeout_s:g} s (it goes on)")
                return REFUSED
            continue
        if s.trial != trial:
            continue
        ended.set()
        time.sleep(0.3)  # the last transitions travel apart from the summary
        _print_events(trial, events)
        print(json.dumps(msgspec.to_builtins(s), indent=2), flush=True)
        if ended_badly(s.ended_because):
            say(f"trial {trial} ended: {s.ended_because}")
            return REFUSED
        return ACCEPTED


def _summary_of(
    trial: int, summaries: queue.SimpleQueue[TrialSummary], wait_s: float
) -> TrialSummary | None:
    """The trial's summary if it comes within `wait_s` (others' are passed over)."""
    deadline = time.monotonic() + wait_s
    while (left := deadline - time.monotonic()) > 0:
        try:
            s = summaries.get(timeout=left)
        except queue.Empty:
            return None
        if s.trial == trial:
            return s
    return None


def _stopped(last: tuple[str, str] | None) -> str:
    """What stopped a trial whose last transition was `last` (from, to) without a summary:
    an e-stop, or a reset (to IDLE from anywhere but DONE); "" if nothing did."""
    if last is None:
        return ""
    if last[1] == "E-STOP":
        return "e-stop (reset before the next start)"
    if last[1] == "IDLE" and last[0] != "DONE":
        return "reset"
    return ""


def _print_events(trial: int, events: queue.SimpleQueue[TrialEvent]) -> tuple[str, str] | None:
    """Print the trial's transitions that came; the last one's (from, to) states, None if
    none came."""
    last = None
    while True:
        try:
            e = events.get_nowait()
        except queue.Empty:
            return last
        if e.trial == trial and e.to_state != e.from_state:
            print(f"  trial {trial}: {e.to_state:<9} {e.reason}", file=sys.stderr, flush=True)
            last = (e.from_state, e.to_state)
