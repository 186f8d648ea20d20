"""The whole system as separate processes on a loopback Zenoh network."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from PIL import Image

from leafbot import config as config_mod
from leafbot.demo import START_ORDER, Cluster, Conductor, free_port
from leafbot.router import open_router
from leafbot.schemas import (
    ArmState,
    CutterStatus,
    OrchestratorCommand,
    OrchestratorReply,
    TrialEvent,
    keys,
)
from leafbot.services.bus import Bus, ZenohSettings

pytestmark = pytest.mark.integration


def test_demo_runs_a_trial_and_records_every_key(
    tmp_path: Path, leafbot_cmd: list[str], child_env: dict[str, str]
) -> None:
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            *leafbot_cmd,
            "demo",
            "--trials",
            "2",
            "--seed",
            str(MOTION_SCENE),  # (a viable leaf in its first view: an attempt, a cut)
            "--time-scale",
            "5",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=400,
        env=child_env,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "Retrieval (2 trials" in proc.stdout
    assert "perception" in proc.stdout and "actuation" in proc.stdout
    # every transition is printed, in order, to the end of each trial
    for trial in (1, 2):
        lines = [ln.split() for ln in proc.stdout.splitlines() if f"trial {trial}: " in ln]
        states = [w[2] for w in lines if len(w) > 2 and w[0] == "trial"]
        assert states[:2] == ["HOME", "PERCEIVE"] and "DONE" in states, states

    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["trials"]) == 2
    assert summary["config"] == {"seed": MOTION_SCENE, "time_scale": 5.0,
                                 "perception_method": "default", "arm_speed": "maximum",
                                 "camera_noise_seed": "frame"}  # fmt: skip
    counts = summary["counts"]
    assert counts["potential"] > 0
    assert counts["viable"] <= counts["candidate"] <= counts["potential"]
    assert counts["captured"] <= sum(len(t["outcomes"]) for t in summary["trials"])
    assert set(summary["times_s"]) == {"perception", "actuation", "overall"}
    # the actuation by phase: each attempt's phases add up to its actuation, and their means
    # to the actuation's mean
    attempts = [a for t in summary["trials"] for a in t["attempts"] if a["viable"]]
    assert attempts, "no viable leaf attempted in the motion scene"
    for a in attempts:
        assert set(a["phases_s"]) <= {"offset", "approach", "cut", "retreat"}
        assert sum(a["phases_s"].values()) == pytest.approx(a["actuation_s"], abs=1e-6)
    phases = summary["actuation_phases_s"]
    assert "offset" in phases and "actuation by phase" in proc.stdout
    total = sum(d["mean"] for d in phases.values())
    assert total == pytest.approx(summary["times_s"]["actuation"]["mean"], abs=1e-6)
    attempted = summary["believed"]["attempts"]
    went = attempted + summary["believed"]["interrupted_at_cut"]  # (none: a run with no fault)
    assert counts["captured"] <= went and f"attempted {attempted} viable leaves" in proc.stdout
    assert summary["rates"]["captured_of_attempted"] == counts["captured"] / went
    with_capture = sum(1 for t in summary["trials"] if t["counts"]["captured"] > 0)
    assert summary["trials_with_a_capture"] == with_capture
    assert f"a leaf captured in {with_capture} of {len(summary['trials'])} trials" in proc.stdout
    # every first-view leaf the robot checked and found not viable is there, with its kind
    not_viable = summary["not_viable"]
    # (a leaf seen otherwise after an attempt is checked again: one not yet is left out)
    assert 0 < sum(not_viable.values()) <= counts["potential"] - counts["viable"]
    assert "not viable (first views' checked leaves): " in proc.stdout
    assert not_viable == {
        k: sum(t["not_viable"].get(k, 0) for t in summary["trials"]) for k in not_viable
    }
    # a picture per trial: the first frame of the trial with what was found and what came of it
    for t in summary["trials"]:
        assert t["picture"] == f"trial-{t['trial']:02d}.png"
        with Image.open(out / t["picture"]) as picture:
            assert picture.size == (848, 480)
            marked = np.asarray(picture.convert("RGB"))
            cyan = (marked[:, :, 0] < 10) & (marked[:, :, 1] > 200) & (marked[:, :, 2] > 240)
            assert cyan.sum() > 10  # candidate circles were drawn on the depth image

    with (out / "session.mcap").open("rb") as f:
        reader = make_reader(f)
        per_topic: dict[str, int] = {}
        for schema, channel, message in reader.iter_messages():
            per_topic[channel.topic] = per_topic.get(channel.topic, 0) + 1
            assert channel.message_encoding == "msgpack"
            assert schema is not None and schema.encoding == "jsonschema"
            decoded = msgpack.unpackb(message.data)
            assert decoded["type"] == schema.name
            assert message.publish_time == decoded["header"]["stamp_ns"]
    assert any(t["outcomes"] for t in summary["trials"]), "no cut judged"
    expected = {keys.key("r1", k) for k in keys.PUBLISHED}
    assert expected <= set(per_topic), f"missing {expected - set(per_topic)}"
    assert per_topic[keys.key("r1", keys.ARM_STATE)] > 20


def _wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


#: A scene whose first view has a viable leaf whatever the frame's noise: 2 in each of 4
#: noise draws (scene 5 had 0-2 once the hidden-outline filter counted the image border).
MOTION_SCENE = 15


class _Cluster:
    """Every service but the recorder on a loopback router, and a test client of it."""

    def __init__(self, tmp_path: Path, *extra: str) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router = open_router(self.endpoint)
        overrides = [
            f'zenoh.connect=["{self.endpoint}"]',
            "sim.time_scale=2",
            f"world.seed={MOTION_SCENE}",
            f'recorder.out="{tmp_path / "s.mcap"}"',
            *extra,
        ]
        self.cluster = Cluster(overrides, tmp_path)
        self.bus = Bus.open(ZenohSettings(mode="client", connect=(self.endpoint,)), "r1", "test")
        self.events: list[TrialEvent] = []
        self.bus.subscribe(keys.ORCHESTRATOR_EVENTS, TrialEvent, self.events.append)
        self.conductor = Conductor(self.bus)

    def command(self, kind: str, cid: str, trial: int = 1) -> OrchestratorReply:
        cmd = OrchestratorCommand(header=self.bus.header(), command_id=cid, kind=kind, trial=trial)
        return self.bus.request(keys.ORCHESTRATOR_CMD, cmd, OrchestratorReply, timeout_s=5)

    def start_a_trial_into_a_motion(self) -> None:
        """Start the services, the scene and trial 1; return once the arm is moving to a leaf."""
        services = tuple(n for n in START_ORDER if n != "recorder")
        for name in services:
            self.cluster.start(name)
        self.conductor.wait_alive(services, self.cluster, 120)
        self.conductor.reset_world(MOTION_SCENE, self.cluster)
        reply = self.command("start", "t1")
        assert reply.accepted, reply.reason
        _wait(
            lambda: (s := self.conductor.state.get()) and s.state in ("OFFSET", "APPROACH"),
            90,
            "the trial to reach a motion",
        )

    def start_and_kill_the_arm(self) -> TrialEvent:
        """Trial 1 under way, then the arm killed with SIGKILL; the FAULT it caused."""
        self.start_a_trial_into_a_motion()
        t_kill = time.monotonic()
        os.kill(self.cluster.procs["arm"].popen.pid, signal.SIGKILL)
        fault = _wait(
            lambda: next((e for e in self.events if e.to_state == "FAULT"), None),
            10,
            "FAULT after the arm was killed",
        )
        assert "lost arm" in fault.reason
        assert time.monotonic() - t_kill < 5.0
        return fault

    def cutter_armed(self) -> bool:
        got: list[CutterStatus] = []
        self.bus.subscribe(keys.CUTTER_STATUS, CutterStatus, got.append)
        return _wait(lambda: got and got[-1], 5, "cutter status").armed

    def close(self) -> None:
        self.cluster.stop_all()
        self.bus.close()
        self.router.close()
        for p in self.cluster.procs.values():
            assert p.popen.poll() is not None, f"{p.name} outlived the test"


def test_killing_the_arm_faults_safely_and_without_resume_the_fault_holds(tmp_path: Path) -> None:
    """orchestrator.resume_after_fault = false: the lost arm's fault holds the trial open
    (no summary), the arm back restarts nothing, and a `reset` ends the trial: its summary
    then goes out, with the attempt the fault cut short."""
    run = _Cluster(tmp_path, "orchestrator.resume_after_fault=false")
    try:
        fault = run.start_and_kill_the_arm()
        assert "`resume` once all are back" in fault.reason, fault.reason
        assert not run.cutter_armed()
        assert run.conductor.summaries.wait_for(lambda s: s.trial == 1, 2.0) is None
        # the arm back does not restart anything: FAULT holds until a command
        run.cluster.start("arm")
        run.conductor.wait_alive(("arm",), run.cluster, 60)
        time.sleep(3.0)
        assert run.conductor.state.get().state == "FAULT"
        assert not run.command("start", "t2", trial=2).accepted
        assert run.command("reset", "x1").accepted
        summary = run.conductor.summaries.wait_for(lambda s: s.trial == 1, 15.0)
        # "fault: lost arm", or, where the kill fell on a request to the arm (the move's, sent
        # as the trial reaches the motion), "fault: arm move_joints: ... no reply ...; lost arm"
        assert summary is not None, "no summary of the trial"
        why = summary.ended_because
        assert why.startswith("fault: ") and why.endswith("lost arm"), why
        # the motion that was under way is in the statistics, marked as interrupted
        assert any(a.interrupted and a.reason.startswith("interrupted in ")
                   for a in summary.attempts)  # fmt: skip
    finally:
        run.close()


def test_killing_the_arm_faults_safely_and_the_trial_resumes_when_it_is_back(
    tmp_path: Path,
) -> None:
    run = _Cluster(tmp_path)
    try:
        fault = run.start_and_kill_the_arm()
        assert "resumes when all are back" in fault.reason
        assert not run.cutter_armed()
        # no summary while the trial waits for the arm
        assert run.conductor.summaries.wait_for(lambda s: s.trial == 1, 2.0) is None
        run.cluster.start("arm")
        resumed = _wait(
            lambda: next((e for e in run.events if e.from_state == "FAULT"), None),
            60,
            "the trial to resume",
        )
        assert resumed.to_state == "HOME" and "resumed" in resumed.reason
        summary = run.conductor.summaries.wait_for(lambda s: s.trial == 1, 240.0)
        assert summary is not None, "the resumed trial did not end"
        assert not summary.ended_because.startswith("fault"), summary.ended_because
        reasons = [a.reason for a in summary.attempts]
        assert any(r.startswith("interrupted in ") for r in reasons), reasons
        # the attempts after the resume are in the same trial's statistics
        assert len(summary.attempts) >= 2
    finally:
        run.close()


def test_estop_mid_motion_stops_disarms_and_latches_until_reset(tmp_path: Path) -> None:
    run = _Cluster(tmp_path)
    try:
        cluster, conductor, command = run.cluster, run.conductor, run.command
        arm_states: list[ArmState] = []
        run.bus.subscribe(keys.ARM_STATE, ArmState, arm_states.append)
        run.start_a_trial_into_a_motion()
        t0 = time.monotonic()
        assert command("estop", "e1").accepted
        _wait(lambda: (s := conductor.state.get()) and s.state == "E-STOP", 2, "E-STOP")
        _wait(lambda: arm_states and not arm_states[-1].moving, 2, "the arm stopped")
        stopped_s = time.monotonic() - t0
        assert not run.cutter_armed()
        print(f"e-stop to E-STOP with the arm still: {stopped_s:.3f} s")
        # latched: the arm gone and back does not resume it, nor does `resume`; `reset` does
        os.kill(cluster.procs["arm"].popen.pid, signal.SIGKILL)
        cluster.procs["arm"].popen.wait(5)
        cluster.start("arm")
        conductor.wait_alive(("arm",), cluster, 60)
        time.sleep(3.0)
        assert conductor.state.get().state == "E-STOP"
        assert not command("resume", "r1").accepted
        assert command("reset", "x1").accepted
        _wait(lambda: (s := conductor.state.get()) and s.state == "IDLE", 5, "IDLE after reset")
    finally:
        run.close()


def test_config_rejects_unknown_service_values() -> None:
    with pytest.raises(config_mod.ConfigError):
        config_mod.load(overrides=["camera.width=1000"], environ={})


def test_ctrl_c_of_the_demo_stops_the_arm_and_disarms_then_stops_every_service(
    tmp_path: Path, leafbot_cmd: list[str], child_env: dict[str, str]
) -> None:
    """Ctrl-C in the demo's terminal (SIGINT to its process group; the services run in
    their own sessions) mid-motion: e-stop first, then every service stopped in order, a
    finished recording and exit code 130."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            *leafbot_cmd,
            "demo",
            "--trials",
            "3",
            "--seed",
            str(MOTION_SCENE),  # a viable leaf in trial 1 whatever the noise
            "--time-scale",
            "2",
            "--out",
            str(out),
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=child_env,
        start_new_session=True,
    )
    lines: list[str] = []
    bus = None
    try:
        assert proc.stdout is not None
        endpoint = None
        while endpoint is None:
            line = proc.stdout.readline()
            assert line, "the demo ended before naming its router:\n" + "".join(lines)
            lines.append(line)
            if "router tcp/" in line:
                endpoint = line.split("router ", 1)[1].split(";", 1)[0].strip()
        bus = Bus.open(ZenohSettings(mode="client", connect=(endpoint,)), "r1", "test")
        arm: list[ArmState] = []
        cutter: list[CutterStatus] = []
        bus.subscribe(keys.ARM_STATE, ArmState, arm.append)
        bus.subscribe(keys.CUTTER_STATUS, CutterStatus, cutter.append)
        # an approach: the arm moving and the cutter armed
        _wait(lambda: arm and cutter and arm[-1].moving and cutter[-1].armed, 240, "an approach")
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)
        try:
            _wait(lambda: not arm[-1].moving and not cutter[-1].armed, 2, "the arm still, disarmed")
        except AssertionError as exc:
            # one arm publishes its states in order; a second (a process some earlier test
            # left, on a reused port) shows as sequence numbers that go back
            back = sum(1 for a, b in itertools.pairwise(arm) if b.header.seq < a.header.seq)
            proc.kill()
            rest, _ = proc.communicate(timeout=10)
            raise AssertionError(
                f"{exc}; arm states going back in sequence: {back} of {len(arm)}; the demo "
                f"said:\n" + ("".join(lines) + rest)[-3000:]
            ) from None
        stopped_s = time.monotonic() - t0
        print(f"Ctrl-C to the arm still and the cutter disarmed: {stopped_s:.3f} s")
        rest, _ = proc.communicate(timeout=120)
        lines.append(rest)
        assert proc.returncode == 130, "".join(lines)[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        if bus is not None:
            bus.close()
    assert "interrupted: e-stop" in "".join(lines)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True
    # the trial the Ctrl-C stopped is there, as far as it went: its approach cut short
    # ("fault: estop" where the step saw the e-stop before the e-stop's own transition)
    stopped = summary["trials"][-1]
    why = stopped["ended_because"]
    assert stopped["interrupted"] is True and (why.startswith("e-stop") or why == "fault: estop")
    assert any(a["interrupted"] for a in stopped["attempts"]), stopped["attempts"]
    with (out / "session.mcap").open("rb") as f:  # finished: the reader gets to its end
        topics = {channel.topic for _, channel, _ in make_reader(f).iter_messages()}
    assert keys.key("r1", keys.ARM_STATE) in topics
    # no service outlives the demo (each child's command line names the run folder)
    left = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if str(out).encode() in cmdline.read_bytes():
                left.append(cmdline.parent.name)
        except OSError:
            pass  # gone meanwhile
    assert not left, f"processes of the demo still running: {left}"


def _trial_cli(endpoint: str, *args: str, timeout_s: float = 240.0) -> subprocess.CompletedProcess:
    """`leafbot trial ARGS` against the router at `endpoint`, as an operator runs it."""
    cmd = [sys.executable, "-m", "leafbot", "trial", *args, "--connect", endpoint]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)


def test_leafbot_trial_starts_follows_and_stops_trials_from_a_terminal(tmp_path: Path) -> None:
    run = _Cluster(tmp_path, "orchestrator.leaves_per_trial=1")
    try:
        services = tuple(n for n in START_ORDER if n != "recorder")
        for name in services:
            run.cluster.start(name)
        run.conductor.wait_alive(services, run.cluster, 120)
        run.conductor.reset_world(MOTION_SCENE, run.cluster)
        paused = _trial_cli(run.endpoint, "pause")
        assert paused.returncode == 1 and "pause refused: nothing to pause" in paused.stderr
        # start and follow: the transitions as they come, then the robot's summary as JSON
        done = _trial_cli(run.endpoint, "start", "--trial", "7")
        assert done.returncode == 0, done.stderr
        summary = json.loads(done.stdout)
        assert summary["trial"] == 7 and summary["type"] == "TrialSummary"
        assert summary["counts"]["viable"] >= 1 and summary["attempts"]
        assert summary["ended_because"] == "leaf cut", summary["ended_because"]
        assert "trial 7: HOME" in done.stderr and "trial 7: DONE" in done.stderr
        assert [e.trial for e in run.events if e.to_state == "DONE"] == [7]
        # a followed trial e-stopped from another terminal: the follower says what ended it
        follower = subprocess.Popen(
            [sys.executable, "-m", "leafbot", "trial", "start", "--trial", "8",
             "--connect", run.endpoint],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            _wait(lambda: (s := run.conductor.state.get()) and s.trial == 8 and s.state
                  not in ("IDLE", "DONE"), 30, "trial 8 under way")  # fmt: skip
            assert _trial_cli(run.endpoint, "estop").returncode == 0
            out, err = follower.communicate(timeout=60)
        finally:
            if follower.poll() is None:
                follower.kill()
                follower.wait(10)
        # (its summary: "fault: estop", where the step saw the e-stop before the e-stop's
        # own transition; "e-stop: ...", where the transition came first, and the follower
        # saw the E-STOP)
        assert follower.returncode == 1 and "trial 8: E-STOP" in err, err
        if "trial 8 ended: fault: estop" in err:
            assert json.loads(out)["ended_because"] == "fault: estop"
        else:  # (where FAULT and E-STOP came together, the summary is the fault's)
            assert "trial 8 ended: e-stop" in err, err
            assert json.loads(out)["ended_because"] in ("e-stop: e-stop command", "fault: estop")
        _wait(lambda: (s := run.conductor.state.get()) and s.state == "E-STOP", 5, "E-STOP")
        refused = _trial_cli(run.endpoint, "resume")
        assert refused.returncode == 1 and "e-stopped: reset first" in refused.stderr
        assert _trial_cli(run.endpoint, "reset").returncode == 0
        _wait(lambda: (s := run.conductor.state.get()) and s.state == "IDLE", 10, "IDLE")
        # a start without following returns once accepted
        started = _trial_cli(run.endpoint, "start", "--trial", "9", "--no-follow")
        assert started.returncode == 0 and "trial 9 started" in started.stderr
        assert started.stdout == ""
        _wait(lambda: (s := run.conductor.state.get()) and s.trial == 9, 30, "trial 9 under way")
        assert _trial_cli(run.endpoint, "estop").returncode == 0
        assert _trial_cli(run.endpoint, "reset").returncode == 0
    finally:
        run.close()


def test_leafbot_trial_says_when_no_orchestrator_answers(router: str) -> None:
    done = _trial_cli(router, "estop", timeout_s=60)
    assert done.returncode == 2
    assert "no orchestrator answered on leafbot/r1/orchestrator/cmd" in done.stderr
