"""The orchestrator service: runs retrieval trials over the bus.

It never reads `world/*`: what it knows comes from perception, the arm and the cutter. A
trial: home, perceive, then for each leaf in the (re-perceived) queue: check viability,
offset pose, linear approach, cut, retreat, verify by a fresh perception; it ends at the
first leaf the robot believes cut, or when the queue is empty.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np

from leafbot.runtime import ServiceContext
from leafbot.schemas import (
    ArmCommand,
    ArmReply,
    ArmState,
    AttemptRecord,
    CutterCommand,
    CutterReply,
    CutterStatus,
    LeafCandidates,
    OrchestratorCommand,
    OrchestratorReply,
    OrchestratorState,
    Pose,
    TrialEvent,
    TrialSummary,
    keys,
)
from leafbot.services.arm.heartbeat import SILENT as ARM_SILENT
from leafbot.services.bus import Latest, RequestError, RequestTimeout

from .machine import RetrievalMachine
from .retrieval import CandidateQueue, Target, plan_retrieval, reachable_verdict, size_ok
from .stats import attempt_times, made_attempt

log = logging.getLogger("leafbot.orchestrator")

REQUIRED = ("arm", "cutter", "camera", "perception")
STATE_PERIOD_S = 0.2


class StepFailed(Exception):
    """A step that cannot go on; the reason says why (the machine goes to FAULT).
    `request_failed`: a request went unanswered (the service, or the link, may be gone).
    `link_lost`: what the step heard says the link was down (the arm stopped the motion for
    want of the orchestrator's states)."""

    def __init__(self, reason: str, request_failed: bool = False, link_lost: bool = False) -> None:
        super().__init__(reason)
        self.request_failed = request_failed or link_lost
        self.link_lost = link_lost


class Stopped(Exception):
    """An e-stop or a pause interrupted a step."""


@dataclass
class TrialRun:
    trial: int
    queue: CandidateQueue
    attempts: list[AttemptRecord] = field(default_factory=list)
    perception_s: float = 0.0
    target: Target | None = None
    target_cut: bool = False
    gates_closed_on_target: bool = False
    reached_offset: bool = False  # this attempt's arm got to the offset pose
    attempt_perception_s: float = 0.0
    attempt_actuation_s: float = 0.0
    # where this attempt's actuation went (robot s): offset, approach, cut, retreat
    attempt_phases_s: dict[str, float] = field(default_factory=dict)
    attempt_start_ns: int = 0
    frame_seq: int = -1  # the frame of the latest view the queue was refreshed from
    ended_because: str = ""
    auto_resumes: int = 0  # faults this trial resumed from by itself
    summary_sent: bool = False  # a trial's summary goes out once (`_publish_summary`)
    cut_sent: bool = False  # this attempt got to CUT (its cut may have happened)


class Orchestrator:
    """The runner: the machine's model; does each state's work over the bus."""

    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx = ctx
        self.cfg = ctx.config.orchestrator
        bus = ctx.bus
        self.state_pub = bus.publisher(keys.ORCHESTRATOR_STATE)
        self.event_pub = bus.publisher(keys.ORCHESTRATOR_EVENTS)
        self.trial_pub = bus.publisher(keys.ORCHESTRATOR_TRIAL)
        self.arm_state: Latest[ArmState] = Latest()
        self.cutter_status: Latest[CutterStatus] = Latest()
        self.candidates: Latest[LeafCandidates] = Latest()
        self.alive: dict[str, bool] = {}
        self.run: TrialRun | None = None
        self.reason = ""
        self.attempt = 0
        self._interrupt = threading.Event()
        self._interrupt_kind = ""
        self._lock = threading.RLock()
        self._start = threading.Event()
        self._requested_trial = 0
        # a fault from a lost service that resumes by itself once every required one is back
        # (orchestrator.resume_after_fault); the trial's summary waits for the trial's end
        self._resumable_fault = False
        self._all_back_since: float | None = None
        # set by an e-stop, cleared only by `reset`: nothing moves, nothing resumes meanwhile
        self._estopped = False
        # a fault after an unanswered request: resumable only if a service is seen gone
        # before this deadline (monotonic s)
        self._loss_deadline: float | None = None
        self._resumable_since: float | None = None  # when the resumable fault began
        self._estop_from = ""  # the state the latest e-stop stopped
        self._start_intent = ""  # what set `_start`: "start" or "resume"
        # required services seen gone since the last step began (cleared only there, before
        # the step's requests go out, so no loss is forgotten in a race with a failing
        # request): a step blocked in a request (a viability check waits up to
        # check_timeout_s) may fail after they are back, and its fault is still theirs
        self._lost_in_step: set[str] = set()
        # The arm's states (25 Hz) as a sign of the link: when the last came (monotonic s),
        # the longest gap between two since the step began, and since when they have come
        # again after a gap of link_quiet_s. A link blip shorter than the Zenoh lease takes
        # no service's liveliness, but it stops the states.
        self._arm_lock = threading.Lock()
        self._arm_seen_at: float | None = None
        self._arm_quiet_in_step_s = 0.0
        self._arm_back_since: float | None = None
        # a fault of a lost link (since `_link_fault_at`, monotonic s): it resumes once the
        # arm's states have come again for resume_settle_s after it, or a lost service's
        # return; if the arm is not heard again by `_loss_deadline`, the trial ends
        self._awaiting_link = False
        self._link_fault_at = 0.0
        self.home_position = np.zeros(3)
        self.machine = RetrievalMachine(model=self)
        self.machine.add_listener(self)

    # --- guards (read by the machine) ---------------------------------------------------
    @property
    def has_target(self) -> bool:
        return self.run is not None and self.run.target is not None

    @property
    def target_viable(self) -> bool:
        return self.has_target and self.run.target.label == "viable"  # type: ignore[union-attr]

    @property
    def target_cut(self) -> bool:
        return self.run is not None and self.run.target_cut

    @property
    def enough_cut(self) -> bool:
        """The trial's leaves are in: `leaves_per_trial` believed cut (0: never, the
        queue running out ends the trial)."""
        n = self.cfg.leaves_per_trial
        if self.run is None or n <= 0 or not self.run.target_cut:
            return False
        return sum(1 for a in self.run.attempts if a.believed_cut) >= n

    # --- machine listener: every transition goes out with its reason --------------------
    def after_transition(self, event: str, source, target) -> None:
        trial = self.run.trial if self.run else 0
        target_id = self.run.target.candidate.candidate_id if self.run and self.run.target else None
        self.event_pub.put(
            TrialEvent(
                header=self.event_pub.header("base"),
                trial=trial,
                attempt=self.attempt,
                event=str(event),
                from_state=source.name,
                to_state=target.name,
                reason=self.reason,
                # frame_seq: the latest view the queue was refreshed from (-1: none yet);
                # on PERCEIVE -> SELECT, the view this trial's leaves were chosen from
                data={"target_id": target_id, "frame_seq": self.run.frame_seq if self.run else -1},
            )
        )
        log.info("%-9s -> %-9s %s", source.name, target.name, self.reason)
        self.publish_state()

    def publish_state(self) -> None:
        run = self.run
        self.state_pub.put(
            OrchestratorState(
                header=self.state_pub.header("base"),
                state=self.machine.state_name,
                trial=run.trial if run else 0,
                attempt=self.attempt,
                target_id=run.target.candidate.candidate_id if run and run.target else None,
                target_stem_m=run.target.plan.stem_m if run and run.target else None,
                queue_length=len(run.queue) if run else 0,
                reason=self.reason,
                busy=self.machine.state_id not in ("idle", "done", "fault", "estop"),
            )
        )

    def send(self, event: str, reason: str = "") -> None:
        with self._lock:
            self.reason = reason
            self.machine.send(event)

    # --- commands ---------------------------------------------------------------------
    def handle_command(self, cmd: OrchestratorCommand) -> OrchestratorReply:
        def reply(ok: bool, reason: str = "") -> OrchestratorReply:
            return OrchestratorReply(
                header=self.state_pub.header("base"),
                command_id=cmd.command_id,
                accepted=ok,
                reason=reason,
            )

        state = self.machine.state_id
        if cmd.kind == "start":
            if state not in ("idle", "done"):
                return reply(False, f"busy in {self.machine.state_name}")
            missing = self.missing()
            if missing:
                return reply(False, f"not alive: {', '.join(missing)}")
            with self._lock:
                # (a start the loop has not taken yet: the state is still IDLE or DONE)
                if self._start.is_set():
                    return reply(False, "a start is pending")
                self._requested_trial = cmd.trial
                self._interrupt.clear()
                self._start_intent = "start"
                self._start.set()
            return reply(True)
        if cmd.kind == "estop":
            self.emergency_stop("e-stop command")  # latches: no resume until a reset
            self._end_resumable_fault("e-stop")
            return reply(True)
        if cmd.kind == "pause":
            if state not in RetrievalMachineActive:
                return reply(False, f"nothing to pause in {self.machine.state_name}")
            self._interrupt_kind = "pause"
            self._interrupt.set()
            return reply(True)
        if cmd.kind == "resume":
            if self._estopped:
                return reply(False, "e-stopped: reset first")
            if state not in ("paused", "fault"):
                return reply(False, f"nothing to resume in {self.machine.state_name}")
            with self._lock:
                if self.machine.state_id == "fault" and not self._resumable_fault:
                    # its summary is out: going on would make a second trial of that number
                    return reply(False, "the fault ended the trial: reset, then start a new one")
                self._interrupt.clear()
                self._start_intent = "resume"
                self._start.set()
            return reply(True)
        if cmd.kind == "reset":
            if state not in ("estop", "fault", "paused"):
                return reply(False, f"reset only from E-STOP, FAULT or PAUSED, not {state}")
            self._end_resumable_fault()
            with self._lock:
                self._estopped = False
                self.send("reset", "reset command")
            return reply(True)
        return reply(False, f"unknown command {cmd.kind}")

    def emergency_stop(self, why: str) -> None:
        """Stop the arm and disarm the cutter now, from whichever thread. A trial under
        way or paused ends here, and its summary goes out: at once where no attempt was
        under way; where one was, from the worker, once it has kept that attempt
        (`_estop_ended`). A fault's trial has sent its own, or sends it when its
        resumable fault ends (`_end_resumable_fault`)."""
        with self._lock:
            self._estopped = True
            state = self.machine.state_id
            open_trial = state in RetrievalMachineActive or state == "paused"
            if self.run is not None and open_trial and not self.run.summary_sent:
                self.run.ended_because = f"e-stop: {why}"
        self._interrupt_kind = "estop"
        self._interrupt.set()
        self._safe_stop()
        with self._lock:
            state = self.machine.state_id
            if state != "estop":
                self._estop_from = state
                self.send("emergency_stop", why)
        if open_trial and self._estop_from not in UNDER_WAY:
            self._publish_summary()

    def _estop_ended(self) -> None:
        """The worker's end of a trial the e-stop stopped: its summary (once)."""
        run = self.run
        if run is None:
            return
        if not run.ended_because:
            run.ended_because = "e-stop"
        self._publish_summary()

    def _safe_stop(self) -> None:
        """Stop the arm and disarm the cutter: both requests go out at once, side by side
        (an arm that does not answer must not hold the disarm back), with no retries, each
        waiting 0.5 s at most. Idempotent: a second one does no harm."""

        def attempt(fn: Callable[[], object]) -> None:
            try:
                fn()
            except Exception as exc:
                log.warning("safe stop: %s", exc)

        arm = threading.Thread(
            target=attempt, args=(self._stop_arm,), name="safe-stop-arm", daemon=True
        )
        arm.start()
        attempt(lambda: self.cutter("disarm", timeout_s=0.5, retries=0, interruptible=False))
        arm.join(1.0)

    def _stop_arm(self) -> None:
        self.ctx.bus.request(
            keys.ARM_CMD,
            ArmCommand(header=self.state_pub.header("base"), command_id=_cid("stop"), kind="stop"),
            ArmReply,
            timeout_s=0.5,
        )

    def _disarm(self) -> None:
        self.cutter("disarm", timeout_s=0.5)

    # --- liveliness -------------------------------------------------------------------
    def on_alive(self, service: str, alive: bool) -> None:
        was = self.alive.get(service)
        self.alive[service] = alive
        if was and not alive and service in REQUIRED:
            log.warning("lost %s (liveliness)", service)
            self._all_back_since = None
            self._lost_in_step.add(service)
            if self.machine.state_id in RetrievalMachineActive:
                self._interrupt_kind = f"{LOST}{service}"
                self._interrupt.set()
        elif alive and service in REQUIRED and self.missing() == []:
            self._all_back_since = time.monotonic()
            if self._resumable_fault:
                log.info(
                    "every required service is back; resuming in %.1f s",
                    self.cfg.resume_settle_s,
                )

    def missing(self) -> list[str]:
        return [s for s in REQUIRED if not self.alive.get(s)]

    @property
    def _quiet_limit_s(self) -> float:
        """The gap in the arm's states that ends their flow (link_quiet_s; 1 s where that
        sign is off, for the settling after a lost link's fault)."""
        return self.cfg.link_quiet_s or 1.0

    def on_arm_state(self, state: ArmState) -> None:
        """Every arm state (Zenoh's thread): its arrival times are the link's pulse."""
        now = time.monotonic()
        with self._arm_lock:
            last = self._arm_seen_at
            gap = now - last if last is not None else 0.0
            self._arm_quiet_in_step_s = max(self._arm_quiet_in_step_s, gap)
            if last is None or gap >= self._quiet_limit_s:
                self._arm_back_since = now
            self._arm_seen_at = now
        self.arm_state.set(state)

    def _arm_quiet_s(self) -> float:
        """The longest the arm's states stayed away since the step began, counting a gap
        that is still open."""
        now = time.monotonic()
        with self._arm_lock:
            open_gap = now - self._arm_seen_at if self._arm_seen_at is not None else 0.0
            return max(self._arm_quiet_in_step_s, open_gap)

    def _link_settled(self) -> bool:
        """The arm's states come, and have come for resume_settle_s since the link's fault
        (or since they came back after a gap, if that was later): a one-way loss, where
        they never stopped, waits the same."""
        now = time.monotonic()
        with self._arm_lock:
            seen, back = self._arm_seen_at, self._arm_back_since
        return (
            seen is not None
            and back is not None
            and now - seen < self._quiet_limit_s
            and now - max(back, self._link_fault_at) >= self.cfg.resume_settle_s
        )

    def _arm_heard_since(self, t: float) -> bool:
        with self._arm_lock:
            return self._arm_seen_at is not None and self._arm_seen_at > t

    def _auto_resume_due(self) -> bool:
        """A resumable fault, and every required service back for `resume_settle_s`."""
        since = self._all_back_since
        return (
            self._resumable_fault
            and self.cfg.resume_after_fault
            and not self._estopped
            and (self._loss_deadline is None or bool(self._lost_in_step) or self._awaiting_link)
            and (not self._awaiting_link or self._link_settled())
            and self.machine.state_id == "fault"
            and since is not None
            and not self.missing()
            and time.monotonic() - since >= self.cfg.resume_settle_s
        )

    def _end_resumable_fault(self, why: str = "") -> None:
        """A resumable fault ended by a reset or an e-stop: the trial ends here."""
        with self._lock:
            pending, self._resumable_fault = self._resumable_fault, False
            self._loss_deadline = None
            self._awaiting_link = False
        if pending and self.run is not None:
            if why:
                self.run.ended_because = f"{self.run.ended_because}; then {why}"
            self._publish_summary()

    # --- helpers over the bus ---------------------------------------------------------
    def check_interrupt(self) -> None:
        if self._estopped:
            raise Stopped("estop")
        if self._interrupt.is_set() or self.ctx.stop.is_set():
            raise Stopped(self._interrupt_kind or "service stopping")

    def _request(
        self,
        who: str,
        key: str,
        cmd,
        reply_type,
        timeout_s: float,
        retries: int,
        interruptible: bool = True,
    ):
        """A request, sent again (the same command, the same id: the services answer a
        repeat without doing it twice) up to `retries` times while it goes unanswered (an
        error reply is not sent again); then the step fails as an unanswered request.
        `interruptible`: nothing goes out, and no reply is acted on, once an e-stop, a pause
        or a lost service has interrupted the step (the safe stop's own disarm is not)."""
        sent = 0
        while True:
            if interruptible:
                self.check_interrupt()
            try:
                reply = self.ctx.bus.request(key, cmd, reply_type, timeout_s=timeout_s)
            except RequestError as exc:
                if isinstance(exc, RequestTimeout) and sent < retries:
                    sent += 1
                    log.warning("%s %s: %s; sending it again", who, cmd.kind, exc)
                    continue
                raise StepFailed(f"{who} {cmd.kind}: {exc}", request_failed=True) from exc
            if interruptible:
                self.check_interrupt()
            return reply

    def arm(self, kind: str, **fields) -> ArmReply:
        cid = _cid(kind)
        cmd = ArmCommand(header=self.state_pub.header("base"), command_id=cid, kind=kind, **fields)
        # a motion command is answered at once; a check plans, which takes longer, so it
        # waits check_timeout_s. Either is sent again while unanswered (the arm answers a
        # repeat as the first, and works out a check only once)
        timeout_s = self.cfg.check_timeout_s if kind == "check" else 2.0
        return self._request(
            "arm", keys.ARM_CMD, cmd, ArmReply, timeout_s, self.cfg.request_retries
        )

    def move(self, kind: str, **fields) -> tuple[bool, str, float]:
        """Command a motion and wait for its end; (succeeded, reason, robot seconds)."""
        reply = self.arm(kind, **fields)
        if not reply.accepted:
            return False, reply.reason, 0.0
        timeout = reply.planned_duration_s / self.ctx.clock.time_scale + self.cfg.command_timeout_s
        deadline = time.monotonic() + timeout
        while True:
            self.check_interrupt()
            s = self.arm_state.wait_for(
                lambda s: (
                    s.command_id == reply.command_id
                    and s.phase in ("succeeded", "failed", "aborted")
                ),
                timeout_s=0.1,
            )
            if s is not None:
                if s.phase == "aborted" and s.fault_reason.startswith(ARM_SILENT):
                    # the arm stopped it: our states did not reach it (a lost link)
                    raise StepFailed(f"arm {kind}: {s.fault_reason}", link_lost=True)
                ok = s.phase == "succeeded"
                return (
                    ok,
                    "" if ok else f"arm {kind} {s.phase}: {s.fault_reason}",
                    (reply.planned_duration_s),
                )
            if time.monotonic() > deadline:
                raise StepFailed(f"arm {kind} did not finish within {timeout:.1f} s")

    def cutter(
        self,
        kind: str,
        timeout_s: float = 2.0,
        retries: int | None = None,
        interruptible: bool = True,
    ) -> CutterReply:
        cmd = CutterCommand(header=self.state_pub.header("base"), command_id=_cid(kind), kind=kind)
        n = self.cfg.request_retries if retries is None else retries
        return self._request(
            "cutter", keys.CUTTER_CMD, cmd, CutterReply, timeout_s, n, interruptible
        )

    def perceive_fresh(self) -> LeafCandidates:
        """Candidates from a frame taken after now (the arm is still)."""
        t0_ns = time.time_ns()
        t0 = time.monotonic()
        deadline = t0 + self.cfg.perception_timeout_s
        count0 = self.candidates.count
        renewed = False
        while True:
            self.check_interrupt()
            msg = self.candidates.wait_for(lambda m: m.frame_stamp_ns > t0_ns, timeout_s=0.1)
            if msg is not None:
                waited = time.monotonic() - t0
                # perception time: the frame wait and the processing, in real seconds, as
                # they would be on the robot (they do not scale with the simulated clock)
                spent = min(waited, msg.timing_ms.get("total", 0.0) / 1000.0 + 1 / 30)
                if self.run:
                    self.run.perception_s += spent
                    self.run.attempt_perception_s += spent
                return msg
            quiet = self.candidates.count == count0
            if quiet and not renewed and time.monotonic() > t0 + self.cfg.perception_timeout_s / 2:
                # nothing at all from perception for half the wait: declare the
                # subscription afresh, in case the router lost it (see `Bus.renew`)
                renewed = True
                n = self.ctx.bus.renew(keys.PERCEPTION_CANDIDATES)
                log.warning(
                    "no candidates message for %.1f s: renewed %d subscription(s)",
                    time.monotonic() - t0,
                    n,
                )
            if time.monotonic() > deadline:
                raise StepFailed(
                    f"no fresh candidates within {self.cfg.perception_timeout_s:.0f} s "
                    f"(perception or camera silent: {self._candidates_seen(t0_ns, count0)})"
                )

    def _candidates_seen(self, t0_ns: int, count0: int) -> str:
        """What came from perception while waiting for a frame taken after `t0_ns`."""
        n = self.candidates.count - count0
        last = self.candidates.get()
        if last is None:
            return "no candidates message came"
        if n == 0:
            return (
                "no candidates message came; the last, before the wait, was for frame "
                f"{last.frame_seq}"
            )
        age_s = (t0_ns - last.frame_stamp_ns) / 1e9
        return (
            f"{n} candidates messages came, all for frames taken before the request; the "
            f"newest, frame {last.frame_seq}, {age_s:.1f} s before it"
        )

    # --- state actions ------------------------------------------------------------------
    def do_home(self) -> None:
        self._disarm()
        ok, why, _ = self.move("home")
        if not ok:
            raise StepFailed(f"cannot go home: {why}")
        s = self.arm_state.get()
        if s is not None:
            self.home_position = s.tool_pose.position_array()
        self.send("homed", "at home")

    def do_perceive(self) -> None:
        msg = self.perceive_fresh()
        assert self.run is not None
        self.run.queue.refresh(msg.candidates)
        self.run.frame_seq = msg.frame_seq
        checked = self.assess_new()
        self.send(
            "perceived",
            f"{len(msg.candidates)} leaves in frame {msg.frame_seq}, {checked} newly checked",
        )

    def assess_new(self) -> int:
        """Label every leaf not yet checked: potential -> candidate -> viable (the arm's check).

        The paper filtered its queue this way before any attempt; doing it for every leaf
        (not only the ones tried) keeps the candidate and viable counts comparable.
        """
        run = self.run
        assert run is not None
        n = 0
        for t in run.queue.targets:
            if t.checked:
                continue
            self.check_interrupt()
            self.assess(t)
            n += 1
        return n

    def assess(self, t: Target) -> None:
        # decided afresh: a leaf checked before (recheck_stale) keeps nothing of that answer
        t.label, t.reason, t.hidden_fallback = "potential", "", False
        t.offset_joints_rad = t.retreat_pose = None
        ok, why = size_ok(t.candidate, self.cfg.min_leaf_length_m, self.cfg.max_leaf_length_m)
        if not ok:
            t.checked, t.reason = True, why
            return
        c = t.candidate
        reply = self.arm(
            "check",
            pose=t.plan.cut_pose,
            offset_pose=t.plan.offset_pose,
            leaf_pose=c.pose_base,
            leaf_size_m=c.size_m,
            stem_m=t.plan.stem_m,
        )  # (a request that fails raises: the leaf stays unchecked)
        t.checked = True
        t.checked_frame = self.run.frame_seq if self.run is not None else -1
        t.detail = dict(reply.detail)
        t.planned_from = t.plan
        if reply.detail.get("candidate"):
            t.label = "candidate"
        t.reason = reply.reason
        if not reply.viable:
            return
        if reply.cut_pose is not None and reply.offset_pose is not None:
            # the arm searched the approach directions and chose this one
            t.plan = replace(t.plan, cut_pose=reply.cut_pose, offset_pose=reply.offset_pose)
        if reply.offset_joints_rad is not None:
            t.offset_joints_rad = tuple(reply.offset_joints_rad)
        t.retreat_pose = reply.retreat_pose
        # reachable, but seen only in part or unsure of its stem end: a candidate (a partly
        # hidden one may be the fallback: do_select)
        viable, why, t.hidden_fallback = reachable_verdict(
            c,
            self.cfg.max_hidden_outline,
            self.cfg.fallback_hidden_outline,
            self.cfg.min_stem_confidence,
        )
        t.label, t.reason = ("viable" if viable else "candidate"), why

    def do_select(self) -> None:
        run = self.run
        assert run is not None
        if sum(map(made_attempt, run.attempts)) >= self.cfg.max_attempts:
            run.target = None
            run.ended_because = f"attempt limit {self.cfg.max_attempts} reached"
            self.send("selected", run.ended_because)
            return
        have_leaf = any(a.believed_cut for a in run.attempts)
        if have_leaf:  # partly hidden leaves were only worth trying for want of a leaf
            run.queue.demote_hidden()
        run.target = run.queue.next(self.home_position)
        note = ""
        if run.target is None and not have_leaf:
            # no leaf yet and none seen whole left: the partly hidden ones it can reach
            promoted = run.queue.promote_hidden()
            if promoted:
                note = (
                    f"; no leaf cut yet and none seen whole left: {promoted} partly hidden "
                    f"(at most {self.cfg.fallback_hidden_outline * 100:.0f} %) made viable"
                )
                run.target = run.queue.next(self.home_position)
        if run.target is None:
            run.ended_because = run.ended_because or "queue empty"
            self.send("selected", "queue empty")
        else:
            self.attempt += 1
            run.attempt_start_ns = time.time_ns()
            run.attempt_actuation_s = 0.0
            run.attempt_phases_s = {}
            run.target_cut = False
            run.gates_closed_on_target = False
            run.cut_sent = False
            run.reached_offset = False
            c = run.target.candidate
            self.send("selected", f"leaf {c.candidate_id} (score {c.score:.2f}){note}")

    def do_check(self) -> None:
        run = self.run
        assert run is not None and run.target is not None
        t = run.target
        if not t.checked:
            self.assess(t)
        elif self.cfg.recheck_stale and t.checked_frame != run.frame_seq:
            # checked against an earlier view: what the attempts since cut or pushed aside
            # may have hidden a branch that the latest view shows
            promoted = t.promoted
            t.plan = plan_retrieval(
                t.candidate, run.queue.petiole_margin_m, run.queue.offset_beyond_tip_m
            )
            self.assess(t)
            if promoted and t.hidden_fallback:  # still the fallback it was made
                t.label = "viable"
            if t.label != "viable":
                log.info(
                    "leaf %d not viable in the latest view: %s", t.candidate.candidate_id, t.reason
                )
        if t.label != "viable":
            self.send("checked", f"not viable: {t.reason}")
            return
        self.send("checked", "viable")

    def do_offset(self) -> None:
        t = self._target()
        self.run.queue.attempting(t)  # type: ignore[union-attr]
        if t.offset_joints_rad is not None:  # the very move the check validated
            ok, why, dur = self.move("move_joints", joints_rad=list(t.offset_joints_rad))
        else:
            ok, why, dur = self.move("move_pose", pose=t.plan.offset_pose)
        self._spent("offset", dur)
        if not ok:
            self.send("failed", f"offset: {why}")
            return
        self.run.reached_offset = True  # type: ignore[union-attr]
        self.send("at_offset", "at the offset pose")

    def do_approach(self) -> None:
        t = self._target()
        r = self.cutter("arm")
        if not r.accepted:
            self.send("failed", f"cutter would not arm: {r.reason}")
            return
        ok, why, dur = self.move("move_linear", pose=t.plan.cut_pose)
        self._spent("approach", dur)
        if not ok:
            self.send("failed", f"approach: {why}")
            return
        self.send("at_leaf", "cutter around the leaf")

    def do_cut(self) -> None:
        self.run.cut_sent = True  # type: ignore[union-attr]  # (from here on the cut may happen)
        before = self.cutter_status.get()
        count0 = before.cut_count if before else 0
        r = self.cutter("cut")
        if not r.accepted:
            self.send("failed", f"cut refused: {r.reason}")
            return
        t0 = self.ctx.clock.robot_s()
        s = None
        deadline = time.monotonic() + 5.0
        while s is None and time.monotonic() < deadline:
            self.check_interrupt()
            s = self.cutter_status.wait_for(
                lambda s: s.cut_count > count0 and s.gates_closed, timeout_s=0.1
            )
        self._spent("cut", self.ctx.clock.robot_s() - t0)
        if s is None:
            self.send("failed", "the gates did not report closed within 5 s")
            return
        self.run.gates_closed_on_target = True  # type: ignore[union-attr]
        self.send("severed", "gates closed")

    def do_retreat(self) -> None:
        t = self._target()
        self._disarm()
        arm_state = self.arm_state.get()
        # from the cut pose, where the check found the move home clear from a little way
        # back: that short line, then home
        short = (
            t.retreat_pose is not None
            and arm_state is not None
            and _near(arm_state.tool_pose, t.plan.cut_pose, 0.01)
        )
        if short:
            ok, why, dur = self.move("move_linear", pose=t.retreat_pose)
            self._spent("retreat", dur)
            if not ok:
                log.warning("short retreat failed (%s): back along the approach", why)
                short = False
                arm_state = self.arm_state.get()
        # else back along the approach line only from on it (past the offset pose); an arm
        # that never got to the offset pose goes home the way it came
        if (
            not short
            and self.run.reached_offset  # type: ignore[union-attr]
            and arm_state is not None
            and not _near(arm_state.tool_pose, t.plan.offset_pose, 0.01)
        ):
            ok, why, dur = self.move("move_linear", pose=t.plan.offset_pose)
            self._spent("retreat", dur)
            if not ok:
                log.warning("retreat along the approach failed (%s); going home directly", why)
        ok, why, dur = self.move("home")
        self._spent("retreat", dur)
        if not ok:
            raise StepFailed(f"cannot return home: {why}")
        self.send("retreated", "home")

    def do_verify(self) -> None:
        run = self.run
        assert run is not None and run.target is not None
        cut_reported = run.gates_closed_on_target  # (disarming opened them again since)
        before = run.target.candidate  # the refresh below re-points the target
        # a fresh view after every attempt, verified or not: the canopy changed, and the
        # next selection is made from it, not from the stale queue
        chosen_from_s = run.attempt_perception_s
        msg = self.perceive_fresh()
        run.queue.refresh(msg.candidates)
        run.frame_seq = msg.frame_seq
        # this view is the one the next leaf is chosen from: its time is the next
        # attempt's, so that every attempt carries one perception, the first one too
        next_view_s = run.attempt_perception_s - chosen_from_s
        run.attempt_perception_s = chosen_from_s
        # (orchestrator.verify = false: the cutter's report alone)
        gone = not run.queue.still_there(before) if self.cfg.verify else cut_reported
        run.target_cut = gone and cut_reported
        self.cutter("open")  # drop the leaf into the collection bin
        self._record_attempt(viable=True, reason="", believed_cut=run.target_cut)
        run.attempt_perception_s = next_view_s
        self.send(
            "verified",
            "leaf gone: cut" if run.target_cut else "leaf still there" if not gone else "no cut",
        )

    def do_done(self) -> None:
        run = self.run
        assert run is not None
        if self.enough_cut:
            n = self.cfg.leaves_per_trial
            run.ended_because = "leaf cut" if n == 1 else f"{n} leaves cut"
        self._publish_summary()
        self.send("finish", run.ended_because)

    # --- bookkeeping ------------------------------------------------------------------
    def _target(self) -> Target:
        assert self.run is not None and self.run.target is not None
        return self.run.target

    def _spent(self, phase: str, dur_s: float) -> None:
        """Add a step's robot time to the attempt's actuation and to its phase."""
        run = self.run
        assert run is not None
        run.attempt_actuation_s += dur_s
        run.attempt_phases_s[phase] = run.attempt_phases_s.get(phase, 0.0) + dur_s

    def _record_attempt(
        self,
        viable: bool,
        reason: str,
        believed_cut: bool = False,
        interrupted: bool = False,
        reached_cut: bool = True,
    ) -> None:
        run = self.run
        assert run is not None and run.target is not None
        act = run.attempt_actuation_s if viable else 0.0
        run.attempts.append(
            AttemptRecord(
                attempt=self.attempt,
                candidate_id=run.target.candidate.candidate_id,
                viable=viable,
                reason=reason,
                believed_cut=believed_cut,
                perception_s=run.attempt_perception_s,
                actuation_s=act,
                overall_s=run.attempt_perception_s + act,
                phases_s=dict(run.attempt_phases_s) if viable else {},
                start_ns=run.attempt_start_ns,
                end_ns=time.time_ns(),
                interrupted=interrupted,
                reached_cut=reached_cut,
            )
        )
        run.attempt_perception_s = 0.0

    def _publish_summary(self) -> None:
        """The trial's summary on `orchestrator/trial`, once: the trial ends where it goes
        out (a fault and an e-stop that race each other both end it)."""
        run = self.run
        if run is None:
            return
        with self._lock:
            if run.summary_sent:
                return
            run.summary_sent = True
        self.trial_pub.put(self.summary())

    def summary(self) -> TrialSummary:
        run = self.run
        assert run is not None
        counts = run.queue.counts()
        counts["believed_cut"] = sum(1 for a in run.attempts if a.believed_cut)
        counts["attempts"] = sum(map(made_attempt, run.attempts))
        # ... of them partly hidden leaves, tried for want of a leaf (do_select)
        counts["fallback"] = sum(1 for t in run.queue.seen if t.tried and t.promoted)
        return TrialSummary(
            header=self.trial_pub.header("base"),
            trial=run.trial,
            counts=counts,
            attempts=run.attempts,
            perception_s=run.perception_s,
            ended_because=run.ended_because,
            not_viable=run.queue.not_viable(),
            times_s=attempt_times(run.attempts),
        )

    # --- the loop -----------------------------------------------------------------------
    ACTIONS: ClassVar[dict[str, Callable[[Orchestrator], None]]] = {
        "home": do_home,
        "perceive": do_perceive,
        "select": do_select,
        "check": do_check,
        "offset": do_offset,
        "approach": do_approach,
        "cut": do_cut,
        "retreat": do_retreat,
        "verify": do_verify,
        "done": do_done,
    }

    def loop(self) -> None:
        while not self.ctx.stop.is_set():
            auto = False
            if not self._start.wait(0.1):
                self._expire_provisional()
                self._expire_resumable()
                with self._lock:
                    if not self._auto_resume_due():
                        continue
                    self._resumable_fault = False  # consumed: one resume per fault
                    self._loss_deadline = None
                    self._awaiting_link = False
                    if self.run is not None:
                        self.run.auto_resumes += 1
                    self._interrupt.clear()
                    self._interrupt_kind = ""
                    auto = True
            self._start.clear()
            try:
                self._begin(resume_only=auto)
            except Exception:
                log.exception("could not start")

    def _begin(self, resume_only: bool = False) -> None:
        with self._lock:
            state = self.machine.state_id
            intent, self._start_intent = self._start_intent, ""
            stale = resume_only and state != "fault"
            # (a resume that found its trial gone by now: an auto-resume went first)
            stale = stale or (not resume_only and intent == "resume" and state in ("idle", "done"))
            if self._estopped or stale:
                # an e-stop or a reset came in between: a trial left open ends here
                if self.run is not None and state in ("fault", "estop", "idle"):
                    self._publish_summary()
                return
        if state in ("idle", "done"):
            self.attempt = 0
            self.run = TrialRun(
                trial=self._requested_trial,
                queue=CandidateQueue(
                    petiole_margin_m=self.cfg.petiole_margin_m,
                    offset_beyond_tip_m=self.cfg.offset_beyond_tip_m,
                ),
            )
            self.send("start", f"trial {self._requested_trial}")
        elif state in ("paused", "fault"):
            with self._lock:  # (an e-stop's transition waits for this one)
                if self._estopped or self.machine.state_id != state:
                    return  # an e-stop came in between; it ends the trial
                if state == "fault" and not resume_only and not self._resumable_fault:
                    return  # the trial ended (its summary out) since the resume was taken
                self._resumable_fault = False
                self._loss_deadline = None  # a `resume` out of a provisional fault
                self._awaiting_link = False
                if self.run is not None:
                    self.run.ended_because = ""
                    # the view before the stop chose no attempt that will be made: the view
                    # after HOME is the next attempt's one perception
                    self.run.attempt_perception_s = 0.0
                self.send(
                    "resume",
                    "resumed: every required service is back" if resume_only else "resume command",
                )
        else:
            return
        self._run_until_rest()

    def _run_until_rest(self) -> None:
        while not self.ctx.stop.is_set():
            state = self.machine.state_id
            action = self.ACTIONS.get(state)
            if action is None:  # idle, fault, paused, estop: wait for a command
                if state == "estop":  # (it came between two steps: the state it stopped)
                    self._interrupted(self._estop_from, "e-stop")
                    self._estop_ended()
                return
            try:
                self._lost_in_step.clear()  # not a new set: on_alive adds to this one
                with self._arm_lock:
                    self._arm_quiet_in_step_s = 0.0
                self.check_interrupt()
                action(self)
            except Stopped as why:
                kind = str(why)
                if self._estopped:
                    self._step_estopped(state)
                    return
                if self.machine.state_id == "done":
                    # a pause or a lost service seen only as the trial reached DONE: the
                    # trial is over, and DONE's step moves nothing; it ends as it was
                    self._interrupt.clear()
                    continue
                self._safe_stop()
                if kind == "pause":
                    self._interrupted(state, "pause")  # (tried again after the resume)
                    with self._lock:
                        if self._estopped:  # (an e-stop between the two: it ends the trial)
                            self._estop_ended()
                            return
                        self.send("pause", "pause command")
                else:
                    self._interrupted(state, kind)
                    if kind.startswith(LOST):  # name every one gone by now, not the first
                        gone = self.missing() or [kind.removeprefix(LOST)]
                        self._fault(LOST + ", ".join(gone), resumable=True)
                    else:
                        self._fault(kind)
                self._interrupt.clear()
                return
            except StepFailed as why:
                if self._estopped:  # (e.g. the e-stop's own stop aborted the motion)
                    self._step_estopped(state)
                    return
                self._safe_stop()
                self._interrupted(state, str(why))
                self._fault_maybe_lost(str(why), why.request_failed, why.link_lost)
                return
            except Exception as exc:  # a bug must still leave the robot safe
                if self._estopped:
                    # an e-stop came during the step, and the step's own transition lost
                    # the race (TransitionNotAllowed): the e-stop has made the robot safe
                    log.info("step %s ended by the e-stop (%r)", state, exc)
                    self._step_estopped(state)
                    return
                log.exception("step %s failed", state)
                self._safe_stop()
                self._interrupted(state, repr(exc))
                self._fault(f"internal error in {state}: {exc!r}")
                return

    def _step_estopped(self, state: str) -> None:
        """The step in `state` ended by an e-stop: whatever the step saw of it (its look
        at the e-stop, a motion the e-stop's stop aborted, a transition refused), the trial
        ends as e-stopped, its attempt kept, and its summary goes out. The e-stop made the
        robot safe, but a command of this step may have gone out between the step's last
        look and the e-stop's own stop and disarm, and reached the arm or the cutter after
        them: once more."""
        self._interrupted(state, "e-stop")
        self._estop_ended()
        self._safe_stop()

    def _interrupted(self, state: str, why: str) -> None:
        """An attempt under way when a fault stopped it is kept in the statistics."""
        run = self.run
        if run is None or run.target is None:
            return
        if state in UNDER_WAY:
            # the gates closed on it before the stop (the cutter said so): it may well be
            # cut, and is not tried again; the fresh view after a resume tells
            closed = run.gates_closed_on_target
            self._record_attempt(
                viable=True,
                reason=f"interrupted in {state}: {why}",
                believed_cut=closed,
                interrupted=True,
                reached_cut=run.cut_sent,
            )
            run.target.tried = closed
        elif state == "check":  # its check was cut short: not checked, not tried
            run.target.checked = False
            run.target.tried = False
        else:
            return
        run.target = None

    def _fault_maybe_lost(self, why: str, request_failed: bool, link_lost: bool = False) -> None:
        """A step failed. With a required service already gone, that was the cause: the
        fault is resumable like a lost one. A request that went unanswered, or a motion the
        arm stopped for want of our states, while the arm's states stayed away for
        `link_quiet_s`: the link was down, if for less than the lease (no liveliness lost);
        the fault resumes once the arm's states have come again for `resume_settle_s`.
        Otherwise a request that went unanswered may be the first sign of a lost link,
        before liveliness says so: FAULT now, and the fault stays resumable for
        `lost_grace_s` in case a service is then seen gone (else the trial ends then, see
        `_expire_provisional`)."""
        # gone now, or gone and back while the step waited on its request: either way the
        # request went unanswered because of them (a step that failed for a reason of its
        # own is not made resumable by a service that blinked meanwhile)
        missing = self.missing() or (sorted(self._lost_in_step) if request_failed else [])
        quiet_s = self._arm_quiet_s()
        quiet = self.cfg.link_quiet_s > 0 and quiet_s >= self.cfg.link_quiet_s
        if missing:
            self._fault(f"{why}; {LOST}{', '.join(missing)}", resumable=True)
        elif request_failed and (link_lost or quiet):
            heard = f"no arm state for {quiet_s:.1f} s" if quiet else "the arm heard none of ours"
            with self._lock:
                self._awaiting_link = True
                self._link_fault_at = time.monotonic()
                # the arm not heard again by then (its process hung, its link gone for
                # good) and no service seen gone: the trial ends
                self._loss_deadline = self._link_fault_at + self.cfg.lost_grace_s
            self._fault(f"{why}; {LOST}link ({heard})", resumable=True, provisional=True)
        elif request_failed and self.cfg.resume_after_fault and self.cfg.lost_grace_s > 0:
            with self._lock:
                self._loss_deadline = time.monotonic() + self.cfg.lost_grace_s
            self._fault(f"{why} (a lost link?)", resumable=True, provisional=True)
        else:
            self._fault(why)

    def _expire_provisional(self) -> None:
        """A fault kept resumable after an unanswered request, with no service seen gone
        within `lost_grace_s` (and, for a lost link's, the arm not heard again): a real
        failure, and the trial ends here."""
        with self._lock:
            link = self._awaiting_link
            due = (
                self._resumable_fault
                and self._loss_deadline is not None
                and not self._lost_in_step
                and time.monotonic() > self._loss_deadline
                and not (link and self._arm_heard_since(self._link_fault_at))
            )
            if not due:
                return
            self._resumable_fault = False
            self._loss_deadline = None
            self._awaiting_link = False
        log.info(
            "%s within %.0f s: the trial ends",
            "the arm was not heard again" if link else "no service went away",
            self.cfg.lost_grace_s,
        )
        if self.run is not None:
            self._publish_summary()

    def _expire_resumable(self) -> None:
        """A resumable fault whose services have not all come back within `resume_wait_s`
        (0: no limit): the trial ends here, and its summary goes out (nothing waits for
        ever; a `reset` then readies the robot for the next trial)."""
        limit = self.cfg.resume_wait_s
        with self._lock:
            since = self._resumable_since
            if not (limit > 0 and self._resumable_fault and since is not None):
                return
            if time.monotonic() - since <= limit:
                return
            now = time.monotonic()
            back = self._all_back_since is not None and not self.missing()
            if back and not self.cfg.resume_after_fault:
                return  # all back, and waiting for a `resume` by hand
            if back and now - self._all_back_since < self.cfg.resume_settle_s + 1.0:
                if not self._awaiting_link:
                    return  # back just now: settling, about to resume
                with self._arm_lock:
                    arm_back = self._arm_back_since
                if arm_back is not None and now - arm_back < self.cfg.resume_settle_s + 1.0:
                    return  # (a lost link's: the arm's states have just come again)
            self._resumable_fault = False
            self._loss_deadline = None
            self._awaiting_link = False
        missing = self.missing()
        log.warning("not resumed within %.0f s (still gone: %s): the trial ends", limit, missing)
        if self.run is not None:
            gone = f" ({', '.join(missing)} still gone)" if missing else ""
            self.run.ended_because += f"; not resumed within {limit:.0f} s{gone}"
            self._publish_summary()

    def _fault(self, why: str, resumable: bool = False, provisional: bool = False) -> None:
        """To FAULT. A resumable fault (a lost service, with `resume_after_fault`) keeps
        the trial open: it goes on once every required service is back; otherwise the
        trial ends here and its summary goes out. `provisional`: the caller has set
        `_loss_deadline` (resumable only if a service is seen gone by then); any other
        fault clears a deadline an earlier fault left."""
        run = self.run
        # (with resume_after_fault off a lost service's fault stays open too, for a
        # `resume` by hand once all are back: `_auto_resume_due` does not take it)
        resumable = resumable and run is not None
        if resumable and run is not None and run.auto_resumes >= self.cfg.max_resumes:
            why += f" (resumed {run.auto_resumes} times this trial: no more)"
            resumable = False
        if run is not None:
            run.ended_because = f"fault: {why}"  # cleared if it resumes
        with self._lock:
            if self.machine.state_id in RetrievalMachineActive or self.machine.state_id == "paused":
                if not resumable:
                    after = ""
                elif self.cfg.resume_after_fault:
                    after = "; resumes when all are back"
                else:
                    after = "; `resume` once all are back"
                self.send("fail", why + after)
                resumable = resumable and not self._estopped
                self._resumable_fault = resumable
                self._resumable_since = time.monotonic() if resumable else None
            else:  # an e-stop got there first
                resumable = False
            if not provisional or not resumable:
                self._loss_deadline = None
            if not resumable:
                self._awaiting_link = False
        if run is not None and not resumable:
            self._publish_summary()


LOST = "lost "  # the interrupt kind of a lost service: "lost arm"
# states in which an attempt is under way (a target chosen and being acted on)
UNDER_WAY = ("offset", "approach", "cut", "retreat", "verify")

RetrievalMachineActive = (
    "home",
    "perceive",
    "select",
    "check",
    "offset",
    "approach",
    "cut",
    "retreat",
    "verify",
)


def _cid(kind: str) -> str:
    return f"{kind}-{uuid.uuid4().hex[:8]}"


def _near(a: Pose, b: Pose, tol_m: float) -> bool:
    return bool(np.linalg.norm(a.position_array() - b.position_array()) <= tol_m)


def run(ctx: ServiceContext) -> None:
    orch = Orchestrator(ctx)
    bus = ctx.bus
    bus.subscribe(keys.ARM_STATE, ArmState, orch.on_arm_state)
    bus.subscribe(keys.CUTTER_STATUS, CutterStatus, orch.cutter_status.set)
    bus.subscribe(keys.PERCEPTION_CANDIDATES, LeafCandidates, orch.candidates.set)
    bus.watch_alive(orch.on_alive)
    bus.serve(keys.ORCHESTRATOR_CMD, OrchestratorCommand, orch.handle_command)
    bus.declare_alive()
    orch.publish_state()
    log.info("orchestrator ready")
    worker = threading.Thread(target=orch.loop, name="orchestrator", daemon=True)
    worker.start()
    # the state at 5 Hz is also the cutter's sign that the orchestrator is there
    while not ctx.stop.wait(STATE_PERIOD_S):
        orch.publish_state()
    orch._safe_stop()
    worker.join(timeout=5.0)
