"""`leafbot demo`: the whole simulated system on one machine, recorded, with the paper's tables.

The demo is the test conductor: it starts an embedded Zenoh router on a free loopback port
and every service as its own OS process, resets the simulated world to a new scene for each
trial (as the paper repositioned the tree), asks the orchestrator to run the trial, and
scores it from the world's judgement of each cut (`world/outcome`), kept apart from what
the robot believed. It writes `session.mcap`, `summary.json` and the service logs to the run
folder. Ctrl-C stops every process it started and leaves a finished MCAP file.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import logging
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from leafbot import config as config_mod
from leafbot.cli import load_config
from leafbot.config import Config
from leafbot.router import open_router
from leafbot.runtime import setup_logging
from leafbot.schemas import (
    CutOutcome,
    DepthFrame,
    LeafCandidates,
    OrchestratorCommand,
    OrchestratorReply,
    OrchestratorState,
    RetreatOutcome,
    TrialEvent,
    TrialSummary,
    WorldCommand,
    WorldReply,
    keys,
)
from leafbot.services.bus import Bus, BusError, Latest, ZenohSettings
from leafbot.services.orchestrator import stats

log = logging.getLogger("leafbot.demo")

START_ORDER = ("recorder", "world", "arm", "cutter", "camera", "perception", "orchestrator")
STOP_ORDER = ("orchestrator", "perception", "camera", "cutter", "arm", "world", "recorder")
PR_SET_PDEATHSIG = 1
RECENT_FRAMES = 10  # depth frames kept for the trial picture (perception lags a few)
DEMO_TIME_SCALE = 5.0  # --time-scale when neither it nor the configuration sets one


class DemoError(Exception):
    """The demo could not run; the message says which service and why."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _die_with_parent() -> None:
    """In the child: get SIGTERM when the demo dies, however it dies (Linux)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


class CtrlC:
    """The demo's Ctrl-C: the e-stop goes out at once, from a thread of its own, whatever
    the main thread is doing, and KeyboardInterrupt then unwinds the main thread. Python
    prints and drops an exception raised inside a finalizer; should that happen to this
    one, the demo's waits see `pressed` (`check`) and raise it again. A second Ctrl-C
    does nothing: it must not cut the e-stop or the orderly stop short.

    Only the main thread calls `handle` and `send_estop` (Python runs signal handlers
    there), so they take no lock: a handler that ran while the main thread held one would
    wait for itself."""

    def __init__(self) -> None:
        self.pressed = threading.Event()
        self.estop: Callable[[], None] | None = None
        self._sender: threading.Thread | None = None

    def handle(self, signum: int, frame: object) -> None:
        if self.pressed.is_set():
            return  # a second Ctrl-C: the first one's e-stop and stop are under way
        self.pressed.set()
        self.send_estop()
        raise KeyboardInterrupt

    def send_estop(self) -> None:
        """Start the e-stop (once); later calls leave the first one be."""
        if self._sender is not None or self.estop is None:
            return
        sender = threading.Thread(target=self.estop, name="estop", daemon=True)
        self._sender = sender
        sender.start()

    def wait_sent(self, timeout_s: float) -> None:
        """Wait for the e-stop's request to be answered (or to time out)."""
        sender = self._sender
        if sender is not None:
            sender.join(timeout_s)

    def check(self) -> None:
        if self.pressed.is_set():
            raise KeyboardInterrupt


@dataclass
class ServiceProcess:
    name: str
    popen: subprocess.Popen
    log_path: Path

    def tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


@dataclass
class Cluster:
    """The service processes of one demo, started and stopped in order."""

    overrides: list[str]
    log_dir: Path
    echo: bool = True
    config_file: str | None = None  # the demo's --config, for every service too
    procs: dict[str, ServiceProcess] = field(default_factory=dict)

    def command(self, name: str) -> list[str]:
        """The command line of service `name`."""
        cmd = [sys.executable, "-m", "leafbot", name]
        if self.config_file:
            cmd += ["--config", self.config_file]
        for o in self.overrides:
            cmd += ["--set", o]
        return cmd

    def start(self, name: str) -> ServiceProcess:
        cmd = self.command(name)
        log_path = self.log_dir / f"{name}.log"
        out = log_path.open("ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        popen = subprocess.Popen(
            cmd,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,  # Ctrl-C reaches the demo only; it stops them in order
            preexec_fn=_die_with_parent,
        )
        out.close()
        proc = ServiceProcess(name, popen, log_path)
        self.procs[name] = proc
        return proc

    def check_running(self) -> None:
        for p in self.procs.values():
            rc = p.popen.poll()
            if rc is not None:
                raise DemoError(f"service {p.name} exited with code {rc}:\n{p.tail()}")

    def stop(self, name: str, timeout_s: float = 10.0) -> None:
        p = self.procs.get(name)
        if p is None or p.popen.poll() is not None:
            return
        p.popen.send_signal(signal.SIGTERM)
        try:
            p.popen.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop in %.0f s: killing it", name, timeout_s)
            p.popen.kill()
            p.popen.wait(5)

    def stop_all(self) -> None:
        for name in STOP_ORDER:
            self.stop(name, timeout_s=30.0 if name == "recorder" else 10.0)
        for name in list(self.procs):
            self.stop(name)


def score_trial(
    summary: TrialSummary,
    outcomes: list[CutOutcome],
    retreats: Sequence[RetreatOutcome] = (),
) -> dict:
    """One trial's counts: potential/candidate/viable from the robot, the rest from the world.
    A collision is a retrieval whose chamber touched a branch on the way to the cut or on
    the way back (`retreats`, by cut index). Per outcome, "collision" is the approach's and
    "retreat_collision" the way back's (None where the world judged no way back: the arm
    was not home again before the trial's end)."""
    c = summary.counts
    counts = {k: int(c.get(k, 0)) for k in ("potential", "candidate", "viable")}
    # the paper's definitions, for the leaf the robot meant (the world's target_id):
    # captured = cutter around it; cut = captured and removed; clean / near miss / middle =
    # where the blade crossed a cut leaf; collateral = a cut that also removed other leaves
    captured = [o for o in outcomes if o.target_id is not None and o.target_id in o.captured_ids]
    cut = [o for o in captured if o.target_id in o.severed_ids]
    counts["captured"] = len(captured)
    counts["cut"] = len(cut)
    counts["clean"] = sum(1 for o in cut if o.category == "clean")
    counts["near_miss"] = sum(1 for o in cut if o.category == "near_miss")
    counts["middle"] = sum(1 for o in cut if o.category == "middle")
    counts["collateral"] = sum(1 for o in outcomes if o.collateral_ids)
    back = {r.cut_index for r in retreats if r.collision}
    judged_back = {r.cut_index for r in retreats}
    counts["collisions"] = sum(1 for o in outcomes if o.collision or o.cut_index in back)
    believed = {
        "cut": int(c.get("believed_cut", 0)),
        "attempts": int(c.get("attempts", 0)),
        "fallback": int(c.get("fallback", 0)),
        # attempts cut short by a fault, a pause or an e-stop (their cuts, if any, are in
        # the world's outcomes all the same)
        "interrupted": sum(1 for a in summary.attempts if a.interrupted),
        "interrupted_at_cut": sum(1 for a in summary.attempts if a.interrupted and a.reached_cut),
    }
    return {
        "trial": summary.trial,
        "counts": counts,
        "believed": believed,
        "ended_because": summary.ended_because,
        "not_viable": dict(summary.not_viable),
        "attempts": [
            {
                "attempt": a.attempt,
                "candidate_id": a.candidate_id,
                "viable": a.viable,
                "reason": a.reason,
                "believed_cut": a.believed_cut,
                "perception_s": a.perception_s,
                "actuation_s": a.actuation_s,
                "overall_s": a.overall_s,
                "phases_s": dict(a.phases_s),
                "interrupted": a.interrupted,
            }
            for a in summary.attempts
        ],
        "outcomes": [
            {
                "category": o.category,
                "target_id": o.target_id,
                "captured_ids": o.captured_ids,
                "severed_ids": o.severed_ids,
                "collateral_ids": o.collateral_ids,
                "collision": o.collision,
                "retreat_collision": o.cut_index in back if o.cut_index in judged_back else None,
                "cut_distance_from_stem_m": o.cut_distance_from_stem_m,
            }
            for o in outcomes
        ],
    }


PHASES = ("offset", "approach", "cut", "retreat")


def _phase_order(phase: str) -> tuple[int, str]:
    return (PHASES.index(phase) if phase in PHASES else len(PHASES), phase)


def build_summary(trials: list[dict], config: Config) -> dict:
    counts = stats.sum_counts([t["counts"] for t in trials])
    # (an attempt a fault, a pause or an e-stop cut short is left out: `made_attempt`)
    attempts = [a for t in trials for a in t["attempts"] if stats.made_attempt(a)]
    times = stats.attempt_times(attempts)
    # an attempt that never reached a phase spent 0 s in it: the phases' means add up to
    # the actuation's mean
    phases = sorted({p for a in attempts for p in a.get("phases_s", {})}, key=_phase_order)
    actuation_phases = {
        p: stats.describe(a.get("phases_s", {}).get(p, 0.0) for a in attempts) for p in phases
    }
    believed = {
        "cut": sum(t["believed"]["cut"] for t in trials),
        "attempts": sum(t["believed"]["attempts"] for t in trials),
        "fallback": sum(t["believed"].get("fallback", 0) for t in trials),
        "interrupted": sum(t["believed"].get("interrupted", 0) for t in trials),
        "interrupted_at_cut": sum(t["believed"].get("interrupted_at_cut", 0) for t in trials),
    }
    not_viable: dict[str, int] = {}
    for t in trials:
        for kind, n in t.get("not_viable", {}).items():
            not_viable[kind] = not_viable.get(kind, 0) + n
    rates = stats.rates(counts)
    # The paper's viable leaves were all attempted (about one a trial); here a scene holds
    # several and a trial ends at the first leaf the robot believes cut, so captured of
    # attempted is the rate that does not depend on how many viable leaves were left over.
    # (an attempt interrupted once it got to CUT may have cut: it is in the denominator
    # too; one interrupted before is no try at the leaf, which is tried again)
    went = believed["attempts"] + believed["interrupted_at_cut"]
    rates["captured_of_attempted"] = counts.get("captured", 0) / went if went else None
    return {
        "counts": counts,
        "rates": rates,
        "times_s": times,
        "actuation_phases_s": actuation_phases,
        "believed": believed,
        # a sample from the tree: the trials in which some leaf ended up in the chamber
        "trials_with_a_capture": sum(1 for t in trials if t["counts"].get("captured", 0) > 0),
        "not_viable": dict(sorted(not_viable.items(), key=lambda kv: -kv[1])),
        "trials": trials,
        "config": {
            "seed": config.world.seed,
            "time_scale": config.sim.time_scale,
            "perception_method": config.perception.method,
            "arm_speed": config.arm.speed,
            # "view": the simulated camera's noise drawn from the view (a repeatable run)
            "camera_noise_seed": config.camera.noise_seed,
        },
    }


class Conductor:
    """Talks to the running system on the demo's behalf."""

    def __init__(self, bus: Bus, ctrl_c: CtrlC | None = None) -> None:
        self.bus = bus
        self.ctrl_c = ctrl_c or CtrlC()
        self.alive: set[str] = set()
        self.outcomes: list[CutOutcome] = []
        self.retreats: list[RetreatOutcome] = []
        self.summaries: Latest[TrialSummary] = Latest()
        self.frames: Latest[DepthFrame] = Latest()
        self.state: Latest[OrchestratorState] = Latest()
        # every transition, in order (the state topic is sampled and can skip a short state)
        self.events: queue.SimpleQueue[TrialEvent] = queue.SimpleQueue()
        self._lock = threading.Lock()
        # for the trial's picture: recent frames and candidates by frame sequence number,
        # the view the trial's leaves were chosen from (its first perception), and the
        # targets the robot went for
        self._recent: dict[int, DepthFrame] = {}
        self._recent_candidates: dict[int, LeafCandidates] = {}
        self._chosen_from: int | None = None  # that view's frame, once its event came
        self._trial_active = False
        self._scene: str | None = None
        self.first_view: tuple[DepthFrame, LeafCandidates] | None = None
        self.targets: list[tuple[int, tuple[float, float, float]]] = []
        bus.watch_alive(self._on_alive)
        bus.subscribe(keys.WORLD_OUTCOME, CutOutcome, self._on_outcome)
        bus.subscribe(keys.WORLD_RETREAT, RetreatOutcome, self._on_retreat)
        bus.subscribe(keys.ORCHESTRATOR_TRIAL, TrialSummary, self.summaries.set)
        bus.subscribe(keys.CAMERA_DEPTH, DepthFrame, self._on_frame)
        bus.subscribe(keys.ORCHESTRATOR_STATE, OrchestratorState, self._on_state)
        bus.subscribe(keys.ORCHESTRATOR_EVENTS, TrialEvent, self._on_event)
        bus.subscribe(keys.PERCEPTION_CANDIDATES, LeafCandidates, self._on_candidates)

    def _on_frame(self, f: DepthFrame) -> None:
        self.frames.set(f)
        with self._lock:
            self._recent[f.header.seq] = f
            while len(self._recent) > RECENT_FRAMES:
                del self._recent[min(self._recent)]

    def _on_candidates(self, c: LeafCandidates) -> None:
        with self._lock:
            self._recent_candidates[c.frame_seq] = c
            while len(self._recent_candidates) > RECENT_FRAMES:
                del self._recent_candidates[min(self._recent_candidates)]
            frame = self._recent.get(c.frame_seq)
            if not self._trial_active or self.first_view is not None or frame is None:
                return
            # (until the trial's PERCEIVE -> SELECT names its view: the first answered)
            if self._scene is None or frame.scene == self._scene:
                self.first_view = (frame, c)

    def _on_event(self, e: TrialEvent) -> None:
        self.events.put(e)
        if e.event != "perceived":
            return
        seq = e.data.get("frame_seq")
        with self._lock:
            if not self._trial_active or self._chosen_from is not None or not isinstance(seq, int):
                return
            frame, cands = self._recent.get(seq), self._recent_candidates.get(seq)
            if frame is not None and cands is not None:
                self._chosen_from = seq
                self.first_view = (frame, cands)  # the view the robot chose its leaves from

    def _on_state(self, st: OrchestratorState) -> None:
        self.state.set(st)
        with self._lock:
            if self._trial_active and st.target_stem_m is not None:
                target = (st.attempt, st.target_stem_m)
                if target not in self.targets:
                    self.targets.append(target)

    def _on_alive(self, name: str, alive: bool) -> None:
        with self._lock:
            (self.alive.add if alive else self.alive.discard)(name)

    def _on_outcome(self, o: CutOutcome) -> None:
        with self._lock:
            self.outcomes.append(o)

    def _on_retreat(self, r: RetreatOutcome) -> None:
        with self._lock:
            self.retreats.append(r)

    def take_outcomes(self) -> list[CutOutcome]:
        with self._lock:
            out, self.outcomes = self.outcomes, []
        return out

    def take_retreats(self, cut_indices: set[int] = frozenset(), wait_s: float = 0.0):
        """The ways back judged so far, waiting up to `wait_s` for those of `cut_indices`
        (the world judges one when the arm is home, which may come after the trial's end)."""
        deadline = time.monotonic() + wait_s
        while True:
            self.ctrl_c.check()
            with self._lock:
                missing = cut_indices - {r.cut_index for r in self.retreats}
                if not missing or time.monotonic() >= deadline:
                    out, self.retreats = self.retreats, []
                    return out
            time.sleep(0.05)

    def wait_alive(self, names: tuple[str, ...], cluster: Cluster, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            self.ctrl_c.check()
            cluster.check_running()
            with self._lock:
                missing = [n for n in names if n not in self.alive]
            if not missing:
                return
            if time.monotonic() > deadline:
                raise DemoError(f"services not alive after {timeout_s:.0f} s: {', '.join(missing)}")
            time.sleep(0.1)

    def reset_world(self, scene_seed: int, cluster: Cluster, timeout_s: float = 60.0) -> None:
        cmd = WorldCommand(
            header=self.bus.header("base"),
            command_id=uuid.uuid4().hex[:8],
            kind="reset",
            scene_seed=scene_seed,
        )
        reply = self.bus.request(keys.WORLD_CMD, cmd, WorldReply, timeout_s=30.0)
        if not reply.accepted:
            raise DemoError(f"world refused scene {scene_seed}: {reply.reason}")
        deadline = time.monotonic() + timeout_s
        while self.frames.wait_for(lambda f: f.scene == str(scene_seed), 0.5) is None:
            self.ctrl_c.check()
            cluster.check_running()
            if time.monotonic() > deadline:
                raise DemoError(f"the camera did not show scene {scene_seed} in {timeout_s:.0f} s")

    def run_trial(
        self, trial: int, cluster: Cluster, timeout_s: float, scene: str | None = None
    ) -> TrialSummary:
        """Run one trial; `scene` (when given) is the only scene its picture may show."""
        self.take_outcomes()
        self.take_retreats()
        with self._lock:
            self._trial_active, self.first_view, self.targets = True, None, []
            self._chosen_from = None
            self._scene = scene
        try:
            return self._run_trial(trial, cluster, timeout_s)
        finally:
            with self._lock:
                self._trial_active = False

    def _run_trial(self, trial: int, cluster: Cluster, timeout_s: float) -> TrialSummary:
        cmd = OrchestratorCommand(
            header=self.bus.header("base"),
            command_id=uuid.uuid4().hex[:8],
            kind="start",
            trial=trial,
        )
        reply = self.bus.request(keys.ORCHESTRATOR_CMD, cmd, OrchestratorReply, timeout_s=5.0)
        if not reply.accepted:
            raise DemoError(f"orchestrator refused trial {trial}: {reply.reason}")
        deadline = time.monotonic() + timeout_s
        done = False
        while True:
            self.ctrl_c.check()
            s = self.summaries.wait_for(lambda s: s.trial == trial, 0.5)
            done |= self._print_events(trial)
            if s is not None:
                # the summary and the last transitions travel apart: let them catch up
                until = time.monotonic() + 1.0
                while not done and time.monotonic() < until:
                    time.sleep(0.05)
                    done |= self._print_events(trial)
                return s
            cluster.check_running()
            if time.monotonic() > deadline:
                raise DemoError(f"trial {trial} did not end within {timeout_s:.0f} s")

    def _print_events(self, trial: int) -> bool:
        """Each of the trial's transitions so far, in order: the state entered and why.
        True once the trial's DONE has been printed."""
        done = False
        while True:
            try:
                e = self.events.get_nowait()
            except queue.Empty:
                return done
            if e.trial == trial and e.to_state != e.from_state:
                print(f"  trial {trial}: {e.to_state:<9} {e.reason}", flush=True)
                done |= e.to_state == "DONE"

    def reset_orchestrator(self) -> None:
        cmd = OrchestratorCommand(
            header=self.bus.header("base"), command_id=uuid.uuid4().hex[:8], kind="reset"
        )
        reply = self.bus.request(keys.ORCHESTRATOR_CMD, cmd, OrchestratorReply, timeout_s=5.0)
        if not reply.accepted:
            raise DemoError(f"orchestrator would not reset: {reply.reason}")

    def estop(self) -> None:
        cmd = OrchestratorCommand(
            header=self.bus.header("base"),
            command_id=uuid.uuid4().hex[:8],
            kind="estop",
        )
        try:
            self.bus.request(keys.ORCHESTRATOR_CMD, cmd, OrchestratorReply, timeout_s=1.0)
        except Exception as exc:
            log.warning("e-stop request: %s", exc)


def demo_config(args: argparse.Namespace, run_dir: Path, endpoint: str) -> tuple[Config, list[str]]:
    children = [
        f'zenoh.connect=["{endpoint}"]',
        'zenoh.mode="client"',
        f"world.seed={args.seed}",
        f'recorder.out="{run_dir / "session.mcap"}"',
    ]
    # The demo's own defaults, where the user's configuration (--config, LEAFBOT_*, --set)
    # leaves the shipped value: the camera at 10 Hz keeps the recording near 3 MB/s (--set
    # camera.rate_hz=30), and the hardware runs 5 times faster than real time.
    user, shipped = load_config(args), config_mod.load(environ={})
    if user.camera.rate_hz == shipped.camera.rate_hz:
        children.append("camera.rate_hz=10")
    if args.time_scale is not None:
        children.append(f"sim.time_scale={args.time_scale}")
    elif user.sim.time_scale == shipped.sim.time_scale:
        children.append(f"sim.time_scale={DEMO_TIME_SCALE}")
    if args.method:
        children.append(f'perception.method="{args.method}"')
    cfg = load_config(args, children)
    # what the children get (with the demo's --config file): the user's --set values and
    # robot id, then the demo's own
    robot = [f"robot={json.dumps(args.robot)}"] if getattr(args, "robot", None) else []
    return cfg, [*args.overrides, *robot, *children]


def run_demo(args: argparse.Namespace) -> int:
    if args.trials < 1:
        print("leafbot demo: --trials must be at least 1", file=sys.stderr)
        return 2
    setup_logging("info", "demo")
    run_dir = Path(args.out or Path("runs") / time.strftime("%Y%m%d-%H%M%S")).resolve()
    if (run_dir / "session.mcap").exists():
        print(
            f"leafbot demo: {run_dir} already holds a session; pick another --out", file=sys.stderr
        )
        return 2
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg, overrides = demo_config(args, run_dir, endpoint)
    print(
        f"leafbot demo: {args.trials} trials, seed {args.seed}, time scale "
        f"{cfg.sim.time_scale:g}, perception {cfg.perception.method}, arm speed {cfg.arm.speed}"
    )
    router = open_router(endpoint)
    # named once it listens: a client may connect to it as soon as it reads this line
    print(f"  router {endpoint}; run folder {run_dir}", flush=True)
    config_file = str(Path(args.config).resolve()) if args.config else None
    cluster = Cluster(overrides, run_dir / "logs", config_file=config_file)
    ctrl_c = CtrlC()
    previous_handler = signal.signal(signal.SIGINT, ctrl_c.handle)
    try:
        return _run(args, cfg, endpoint, run_dir, router, cluster, ctrl_c)
    finally:
        signal.signal(signal.SIGINT, previous_handler)


def _run(
    args: argparse.Namespace,
    cfg: Config,
    endpoint: str,
    run_dir: Path,
    router,
    cluster: Cluster,
    ctrl_c: CtrlC,
) -> int:
    bus = None
    interrupted = False
    trials: list[dict] = []
    conductor: Conductor | None = None
    current: tuple[int, int] | None = None  # the trial under way, and its scene
    try:
        bus = Bus.open(ZenohSettings(mode="client", connect=(endpoint,)), cfg.robot, "demo")
        conductor = Conductor(bus, ctrl_c)
        ctrl_c.estop = conductor.estop
        names = [n for n in START_ORDER if not (args.no_record and n == "recorder")]
        for name in names:
            cluster.start(name)
        print(f"  started {', '.join(names)}; waiting for them to come alive", flush=True)
        conductor.wait_alive(tuple(names), cluster, timeout_s=120.0)
        for i in range(1, args.trials + 1):
            scene = args.seed + i - 1
            print(f"trial {i}/{args.trials}: scene {scene}", flush=True)
            conductor.reset_world(scene, cluster)
            current = (i, scene)
            summary = conductor.run_trial(i, cluster, timeout_s=600.0, scene=str(scene))
            if summary.ended_because.startswith("fault"):
                print(f"  trial {i} faulted ({summary.ended_because}); resetting", flush=True)
                conductor.reset_orchestrator()
            outcomes = conductor.take_outcomes()
            retreats = conductor.take_retreats({o.cut_index for o in outcomes}, wait_s=3.0)
            scored = score_trial(summary, outcomes, retreats)
            scored["scene_seed"] = scene
            back = {r.cut_index for r in retreats if r.collision}
            scored["picture"] = _trial_picture(run_dir, i, conductor, outcomes, summary, back)
            trials.append(scored)
            current = None
            c = scored["counts"]
            print(
                f"trial {i}/{args.trials} done: {summary.ended_because}; "
                f"potential {c['potential']}, viable {c['viable']}, captured {c['captured']}, "
                f"cut {c['cut']}, clean {c['clean']}",
                flush=True,
            )
    except KeyboardInterrupt:
        interrupted = True
        print("\ninterrupted: e-stop, then stopping every service", flush=True)
        ctrl_c.send_estop()  # sent already by the handler; `_finish` waits for its answer
        if conductor is not None and current is not None:
            partial = _stopped_trial(conductor, ctrl_c, *current)
            if partial is not None:
                trials.append(partial)
    except (DemoError, BusError) as exc:  # a service died or would not answer
        print(f"leafbot demo: {exc}", file=sys.stderr, flush=True)
        if ctrl_c.estop is not None:  # (set once the conductor is there)
            ctrl_c.estop()
        _finish(cluster, bus, router, ctrl_c)
        _write(run_dir, trials, cfg, interrupted=True)
        return 1
    _finish(cluster, bus, router, ctrl_c)
    summary = _write(run_dir, trials, cfg, interrupted)
    print()
    print(stats.format_tables(summary["counts"], summary["times_s"], len(trials)))
    phases = summary["actuation_phases_s"]
    if phases:
        print(
            "actuation by phase (robot s, mean): "
            + ", ".join(f"{p} {d['mean']:.2f}" for p, d in phases.items() if d["mean"] is not None)
        )
    b, r = summary["believed"], summary["rates"]["captured_of_attempted"]
    print(
        f"\nattempted {b['attempts']} viable leaves"
        + (f" ({b['fallback']} partly hidden, in trials with no leaf yet)" if b["fallback"] else "")
        + (f", and {b['interrupted']} attempts cut short" if b["interrupted"] else "")
        + f": captured {summary['counts']['captured']}"
        + ("" if r is None else f" ({100 * r:.1f} % of attempted)")
        + f"; the robot believed {b['cut']} cut; a leaf captured in "
        + f"{summary['trials_with_a_capture']} of {len(summary['trials'])} trials"
    )
    if summary["not_viable"]:
        print(
            "not viable (first views' checked leaves): "
            + ", ".join(f"{kind} {n}" for kind, n in summary["not_viable"].items())
        )
    print()
    print(f"wrote {run_dir / 'summary.json'}")
    if not args.no_record:
        print(f"wrote {run_dir / 'session.mcap'}")
    return 130 if interrupted else 0


def _trial_picture(
    run_dir: Path,
    trial: int,
    conductor: Conductor,
    outcomes: list[CutOutcome],
    s: TrialSummary,
    retreat_collisions: set[int] = frozenset(),
) -> str | None:
    """`trial-NN.png` in the run folder (its name), or None when no frame was answered."""
    from leafbot.trial_picture import draw_trial

    if conductor.first_view is None:
        return None
    frame, candidates = conductor.first_view
    path = run_dir / f"trial-{trial:02d}.png"
    title = (
        f"trial {trial}, scene {frame.scene}: {len(candidates.candidates)} candidates, "
        f"{len(s.attempts)} attempts"
    )
    # the leaves the arm went for (the state names every leaf checked, viable or not)
    went = {a.attempt for a in s.attempts if a.viable}
    targets = [t for t in conductor.targets if t[0] in went]
    try:
        draw_trial(path, frame, candidates, targets, outcomes, title, retreat_collisions)
    except Exception as exc:  # a picture must never cost the run its numbers
        log.warning("trial %d picture: %s", trial, exc)
        return None
    return path.name


def _stopped_trial(conductor: Conductor, ctrl_c: CtrlC, trial: int, scene: int) -> dict | None:
    """The trial a Ctrl-C e-stopped, scored as far as it went (`"interrupted": true`): the
    orchestrator's summary of it, if it comes within 2 s of the e-stop, with the world's
    judgement of the cuts made so far (the ways back not waited for); None without it."""
    ctrl_c.wait_sent(2.0)
    s = conductor.summaries.wait_for(lambda s: s.trial == trial, 2.0)
    if s is None:
        return None
    scored = score_trial(s, conductor.take_outcomes())
    scored["scene_seed"] = scene
    scored["interrupted"] = True
    scored["picture"] = None
    return scored


def _finish(cluster: Cluster, bus: Bus | None, router, ctrl_c: CtrlC) -> None:
    # a Ctrl-C now must not cut the cleanup
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        ctrl_c.wait_sent(2.0)  # an e-stop on its way: answered before anything stops
        cluster.stop_all()
    finally:
        if bus is not None:
            bus.close()
        router.close()
        signal.signal(signal.SIGINT, handler)


def _write(run_dir: Path, trials: list[dict], cfg: Config, interrupted: bool) -> dict:
    summary = build_summary(trials, cfg)
    summary["interrupted"] = interrupted
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
