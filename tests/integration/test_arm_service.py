"""The arm service as its own process on a loopback router: state rate, motion, stop, and
commands it must refuse."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from leafbot import config
from leafbot.demo import Cluster, Conductor, free_port
from leafbot.router import open_router
from leafbot.schemas import ArmCommand, ArmReply, ArmState, Pose, keys
from leafbot.services.bus import Bus, ZenohSettings
from leafbot.services.world.layout import arm_model

pytestmark = pytest.mark.integration


def _wait(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if v := pred():
            return v
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


def test_arm_service_moves_stops_and_refuses(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    cluster = Cluster([f'zenoh.connect=["{endpoint}"]', "sim.time_scale=1"], tmp_path)
    bus = Bus.open(ZenohSettings(mode="client", connect=(endpoint,)), "r1", "orchestrator")
    states: list[tuple[float, ArmState]] = []
    lock = threading.Lock()

    def on_state(s: ArmState) -> None:
        with lock:
            states.append((time.monotonic(), s))

    def latest() -> ArmState:
        with lock:
            return states[-1][1]

    def cmd(kind: str, cid: str, **kw) -> ArmReply:
        c = ArmCommand(header=bus.header(), command_id=cid, kind=kind, **kw)  # type: ignore[arg-type]
        return bus.request(keys.ARM_CMD, c, ArmReply, timeout_s=10.0)

    try:
        bus.subscribe(keys.ARM_STATE, ArmState, on_state)
        cluster.start("arm")
        Conductor(bus).wait_alive(("arm",), cluster, 60.0)
        _wait(lambda: len(states) > 30, 20, "arm/state")
        with lock:
            t = [s[0] for s in states[-26:]]
        rate_hz = 25 / (t[-1] - t[0])
        assert rate_hz >= 20.0, rate_hz
        home = np.array(latest().joints_rad)

        # a viability check (here of the cutter's pose at home: no cloud yet), sent again
        # with its id (its reply lost): answered as the first, not planned again
        at = arm_model(config.load(environ={})).fk(home, "cutter")
        z = at.rotation_matrix()[:, 2]
        cut = Pose.from_arrays(at.position, at.quat_xyzw)
        offset = Pose.from_arrays(at.position - 0.1 * z, at.quat_xyzw)
        first = cmd("check", "c1", pose=cut, offset_pose=offset)
        assert first.accepted and first.viable, first.reason
        repeat = cmd("check", "c1", pose=cut, offset_pose=offset)
        assert repeat == first  # the very reply: its header (stamp, seq) too
        other = cmd("check", "c2", pose=cut, offset_pose=offset)
        assert other.viable and other.header.seq != first.header.seq  # a new check is new

        # a long joint move: accepted, moving, and a second motion while moving is refused
        goal = home + np.array([0.6, 0.0, 0.0, 0.0, 0.0, 0.0])
        r = cmd("move_joints", "m1", joints_rad=[float(v) for v in goal])
        assert r.accepted and r.planned_duration_s > 1.0, r.reason
        m1_planned_s = r.planned_duration_s
        _wait(lambda: latest().moving and latest().command_id == "m1", 5, "moving")
        busy = cmd("move_joints", "m2", joints_rad=[float(v) for v in home])
        assert not busy.accepted and busy.reason
        # the same command sent again (its reply lost): answered as the first, not restarted
        again = cmd("move_joints", "m1", joints_rad=[float(v) for v in goal])
        assert again.accepted and again.planned_duration_s == r.planned_duration_s
        assert latest().moving and latest().command_id == "m1"
        # stop halts within about one control cycle (40 ms at 25 Hz), here within 3 states
        sent = time.monotonic()
        assert cmd("stop", "s1").accepted
        stopped = _wait(lambda: not latest().moving and latest(), 2, "stopped")
        assert stopped.phase == "aborted"
        with lock:
            after = [s for tt, s in states if tt >= sent]
        assert len([s for s in after if s.moving]) <= 3
        q_stop = np.array(stopped.joints_rad)
        time.sleep(0.3)
        np.testing.assert_allclose(latest().joints_rad, q_stop, atol=1e-9)  # it stays put
        assert 0.0 < abs(q_stop[0] - home[0]) < 0.6  # stopped part-way

        # bad input: a rejection with a reason, never a motion
        for kw in (
            {"joints_rad": [0.0] * 5},
            {"joints_rad": [math.nan] * 6},
        ):
            r = cmd("move_joints", "bad", **kw)
            assert not r.accepted and r.reason, kw
        for pose in (
            Pose(position=(math.nan, 0.0, 0.4)),
            Pose(position=(0.3, 0.0, 0.4), orientation=(0.0, 0.0, 0.0, 3.0)),
            Pose(position=(3.0, 0.0, 0.4)),
        ):
            r = cmd("move_pose", "bad", pose=pose)
            assert not r.accepted and r.reason, pose
        time.sleep(0.2)
        assert not latest().moving
        np.testing.assert_allclose(latest().joints_rad, q_stop, atol=1e-9)

        # m1 again, late, after the stop and another motion (m3, done): answered as before,
        # and nothing moves
        back = q_stop + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
        assert cmd("move_joints", "m3", joints_rad=[float(v) for v in back]).accepted
        _wait(lambda: latest().command_id == "m3" and latest().phase == "succeeded", 5, "m3")
        late = cmd("move_joints", "m1", joints_rad=[float(v) for v in goal])
        assert late.accepted and late.planned_duration_s == m1_planned_s
        time.sleep(0.3)
        assert not latest().moving and latest().command_id == "m3"
        np.testing.assert_allclose(latest().joints_rad, back, atol=1e-9)
    finally:
        cluster.stop_all()
        bus.close()
        router.close()


def test_the_orchestrators_motion_stops_when_its_states_stop(tmp_path: Path) -> None:
    """The orchestrator's state is the arm's heartbeat: a motion it commanded while its
    states were coming runs to its end while they keep coming, and stops about
    `arm.orchestrator_timeout_s` (1 s) after they stop, saying why. The stop the orchestrator
    would send cannot cross a link that is down, and the robot's router may keep the lost
    laptop's session until it reconnects (docs/deploy.md)."""
    from leafbot.schemas import OrchestratorState
    from leafbot.services.arm.heartbeat import SILENT

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(endpoint)
    cluster = Cluster([f'zenoh.connect=["{endpoint}"]', "sim.time_scale=1"], tmp_path)
    bus = Bus.open(ZenohSettings(mode="client", connect=(endpoint,)), "r1", "orchestrator")
    states: list[ArmState] = []
    lock = threading.Lock()
    beating = threading.Event()
    stop = threading.Event()

    def on_state(s: ArmState) -> None:
        with lock:
            states.append(s)

    def latest() -> ArmState:
        with lock:
            return states[-1]

    def heart() -> None:  # the orchestrator's state, every 0.2 s, while `beating` is set
        pub = bus.publisher(keys.ORCHESTRATOR_STATE)
        while not stop.wait(0.2):
            if beating.is_set():
                pub.put(
                    OrchestratorState(header=pub.header(), state="APPROACH", trial=1, attempt=1)
                )

    def cmd(kind: str, cid: str, **kw) -> ArmReply:
        c = ArmCommand(header=bus.header(), command_id=cid, kind=kind, **kw)  # type: ignore[arg-type]
        return bus.request(keys.ARM_CMD, c, ArmReply, timeout_s=10.0)

    threading.Thread(target=heart, daemon=True).start()
    try:
        bus.subscribe(keys.ARM_STATE, ArmState, on_state)
        cluster.start("arm")
        Conductor(bus).wait_alive(("arm",), cluster, 60.0)
        _wait(lambda: len(states) > 5, 20, "arm/state")
        home = np.array(latest().joints_rad)
        beating.set()
        time.sleep(0.6)
        # beating throughout: a 1.5 s move runs to its end
        out = home + np.array([0.9, 0.0, 0.0, 0.0, 0.0, 0.0])
        r = cmd("move_joints", "h1", joints_rad=[float(v) for v in out])
        assert r.accepted and r.planned_duration_s > 1.2, (r.reason, r.planned_duration_s)
        done = _wait(
            lambda: (s := latest()).command_id == "h1" and s.phase != "executing" and s,
            10,
            "the first move's end",
        )
        assert done.phase == "succeeded", (done.phase, done.fault_reason)
        # beating at the command, then silent: the move stops about 1 s later, part-way
        r = cmd("move_joints", "h2", joints_rad=[float(v) for v in home])
        assert r.accepted and r.planned_duration_s > 1.2, r.reason
        beating.clear()
        silent = time.monotonic()
        stopped = _wait(
            lambda: (s := latest()).command_id == "h2" and s.phase != "executing" and s,
            10,
            "the second move's end",
        )
        stopped_after_s = time.monotonic() - silent
        assert stopped.phase == "aborted" and stopped.fault_reason.startswith(SILENT), (
            stopped.phase,
            stopped.fault_reason,
        )
        assert 0.8 < stopped_after_s < 1.5, stopped_after_s  # the last beat + 1 s, at 25 Hz
        q = np.array(stopped.joints_rad)
        assert 0.0 < abs(q[0] - out[0]) < 0.9  # part-way home
        # with no orchestrator state coming at the command, a move runs to its end (the same
        # source; the unit test holds that another source's move is not watched)
        r = cmd("move_joints", "h3", joints_rad=[float(v) for v in home])
        assert r.accepted, r.reason
        done = _wait(
            lambda: (s := latest()).command_id == "h3" and s.phase != "executing" and s,
            10,
            "the tool's move's end",
        )
        assert done.phase == "succeeded", (done.phase, done.fault_reason)
        assert not states[-1].moving
    finally:
        stop.set()
        cluster.stop_all()
        bus.close()
        router.close()
