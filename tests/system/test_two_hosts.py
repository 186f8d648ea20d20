"""Robot and laptop as two network namespaces joined by a veth pair (root, `ip netns`).

The services split as in docker-compose.yml's profiles: the router, world, arm, cutter and
camera in the "robot" namespace (192.0.2.1), perception, orchestrator and recorder in the
"laptop" one (192.0.2.2), all clients of the robot's router (the robot's on loopback, the
laptop's over the veth). Addresses are from TEST-NET-1
(RFC 5737) and exist only inside these namespaces; the namespaces are removed after every
test, pass or fail. Each fault's figure is printed and kept as a junit property.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from leafbot.schemas import keys
from leafbot.services.recorder.reading import Recording

pytestmark = pytest.mark.system

REPO = Path(__file__).resolve().parents[2]
ROBOT_ADDR, LAPTOP_ADDR = "192.0.2.1", "192.0.2.2"
ENDPOINT = f"tcp/{ROBOT_ADDR}:7447"  # the laptop's way to the robot's router
# the robot's own services' way, as in docker-compose.yml: loopback, where the router's
# `qos.network` rules keep the publishers' blocking (config/zenoh/robot-router.json5)
ROBOT_LOCAL = "tcp/127.0.0.1:7447"
ROBOT_SERVICES = ("world", "arm", "cutter", "camera")
LAPTOP_SERVICES = ("recorder", "perception", "orchestrator")
TIME_SCALE = 10

# Runs in a namespace: prints one JSON line per liveliness change, orchestrator state,
# cutter arming and arm motion change (with time.time()), so the test can time what it
# sees. Zenoh calls back from several threads, and print() writes the text and the newline
# separately: unlocked, two events could share a line and both be lost (this was the
# "observer never sees a service").
OBSERVER = r"""
import json, logging, sys, threading, time
logging.basicConfig(level=logging.DEBUG, format="%(asctime)s %(name)s %(message)s")
for noisy in ("zenoh", "urllib3"):
    logging.getLogger(noisy).setLevel(logging.WARNING)
from leafbot.schemas import ArmState, CutterStatus, OrchestratorState, keys
from leafbot.services.bus import Bus, ZenohSettings
s = ZenohSettings(config_file=sys.argv[2], mode="client", connect=(sys.argv[1],))
last = {}
lock = threading.Lock()
def say(**kw):
    with lock:
        sys.stdout.write(json.dumps(dict(t=time.time(), **kw)) + "\n")
        sys.stdout.flush()
def changed(kind, value):
    with lock:
        if last.get(kind) == value:
            return
        last[kind] = value
    say(kind=kind, value=value)
with Bus.open(s, "r1", "observer") as bus:
    bus.watch_alive(lambda name, up: say(kind="alive", name=name, up=up))
    bus.subscribe(keys.ORCHESTRATOR_STATE, OrchestratorState, lambda m: changed("orch", m.state))
    bus.subscribe(keys.CUTTER_STATUS, CutterStatus, lambda m: changed("armed", m.armed))
    bus.subscribe(keys.ARM_STATE, ArmState, lambda m: changed("moving", m.moving))
    say(kind="ready")
    sys.stdin.read()
"""

# Runs in the laptop namespace: one trial (reset the world, start, wait for the summary).
CONDUCT = r"""
import json, sys
from leafbot.demo import Conductor
from leafbot.services.bus import Bus, ZenohSettings
class NoCluster:
    def check_running(self): pass
trial, seed, timeout_s = int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5])
s = ZenohSettings(config_file=sys.argv[2], mode="client", connect=(sys.argv[1],))
with Bus.open(s, "r1", "conductor") as bus:
    c = Conductor(bus)
    c.wait_alive(("world", "arm", "cutter", "camera", "perception", "orchestrator"),
                 NoCluster(), 60.0)
    if len(sys.argv) > 6 and sys.argv[6] == "reset":  # out of FAULT after an outage
        import uuid
        from leafbot.schemas import OrchestratorCommand, OrchestratorReply, keys
        cmd = OrchestratorCommand(header=bus.header("base"), command_id=uuid.uuid4().hex[:8],
                                  kind="reset")
        bus.request(keys.ORCHESTRATOR_CMD, cmd, OrchestratorReply, timeout_s=5.0)
    c.reset_world(seed, NoCluster(), 60.0)
    summary = c.run_trial(trial, NoCluster(), timeout_s)
    print(json.dumps({"trial": summary.trial, "ended_because": summary.ended_because,
                      "attempts": len(summary.attempts)}), flush=True)
"""


def _sh(*cmd: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, check=check, capture_output=True, text=True, timeout=30)


@dataclass
class Observer:
    popen: subprocess.Popen[str]
    events: list[dict] = field(default_factory=list)
    garbled: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def start_reading(self) -> None:
        def read() -> None:
            assert self.popen.stdout is not None
            for line in self.popen.stdout:
                try:
                    event = json.loads(line)
                except ValueError:
                    with self.lock:
                        self.garbled.append(line)
                    continue
                with self.lock:
                    self.events.append(event)

        threading.Thread(target=read, daemon=True).start()

    def wait(self, timeout_s: float, after: float = 0.0, **match: object) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                for e in self.events:
                    if e["t"] >= after and all(e.get(k) == v for k, v in match.items()):
                        return e
            time.sleep(0.02)
        return None


@dataclass
class TwoHosts:
    robot: str
    laptop: str
    robot_dev: str
    laptop_dev: str
    tmp: Path
    time_scale: float = TIME_SCALE
    sets: tuple[str, ...] = ()  # more configuration for every service
    # every client's Zenoh config: the fixture's copy of the laptop's, without shared memory
    zcfg: Path = REPO / "config" / "zenoh" / "laptop-client.json5"
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    helpers: list[subprocess.Popen[str]] = field(default_factory=list)

    def ns_of(self, name: str) -> str:
        return self.laptop if name in (*LAPTOP_SERVICES, "observer-laptop") else self.robot

    def exec_prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def endpoint(self, ns: str) -> str:
        return ROBOT_LOCAL if ns == self.robot else ENDPOINT

    def start(self, name: str) -> None:
        ns = self.ns_of(name)
        zcfg = self.zcfg
        cmd = [*self.exec_prefix(ns), sys.executable, "-m", "leafbot", name]
        sets = [
            f"sim.time_scale={self.time_scale}",
            "camera.rate_hz=10",
            f'zenoh.connect=["{self.endpoint(ns)}"]',
            f'zenoh.config_file="{zcfg}"',
            f'recorder.out="{self.tmp / "laptop.mcap"}"',
            *self.sets,
        ]
        for s in sets:
            cmd += ["--set", s]
        log = (self.tmp / f"{name}.log").open("ab")
        self.procs[name] = subprocess.Popen(
            cmd,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            start_new_session=True,
        )
        log.close()

    def wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        for name in self.procs:
            if name == "router":
                continue
            log = self.tmp / f"{name}.log"
            while not any(w in log.read_text(errors="replace") for w in (" ready", "recording ")):
                assert self.procs[name].poll() is None, f"{name} exited\n{self.logs()}"
                assert time.monotonic() < deadline, f"{name} not ready\n{self.logs()}"
                time.sleep(0.1)

    def observer(self, ns: str) -> Observer:
        zcfg = self.zcfg
        p = subprocess.Popen(
            [*self.exec_prefix(ns), sys.executable, "-c", OBSERVER, self.endpoint(ns), str(zcfg)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=(self.tmp / f"observer-{len(self.helpers)}.log").open("ab"),
            text=True,
        )
        self.helpers.append(p)
        obs = Observer(p)
        obs.start_reading()
        assert obs.wait(30.0, kind="ready"), f"the observer did not start {obs.garbled}"
        return obs

    def conduct(self, trial: int, seed: int, timeout_s: float = 240.0, reset: bool = False) -> dict:
        """Run trial `trial` on scene `seed` from the laptop's side; its summary, once it
        ended without a fault."""
        zcfg = self.zcfg
        # (a helper: kill_all stops it if the test fails while it runs in a thread)
        p = subprocess.Popen(
            [
                *self.exec_prefix(self.laptop),
                sys.executable,
                "-c",
                CONDUCT,
                ENDPOINT,
                str(zcfg),
                str(trial),
                str(seed),
                str(timeout_s),
                "reset" if reset else "",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.helpers.append(p)
        try:
            out, err = p.communicate(timeout=timeout_s + 120)
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
        assert p.returncode == 0, err[-3000:] + self.logs()
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["trial"] == trial, summary
        assert not summary["ended_because"].startswith("fault"), f"{summary}\n{self.logs(40)}"
        return summary

    def cut_link(self, seconds: float) -> tuple[float, float]:
        """The link between the hosts down for `seconds`; (down, up) in time.time()."""
        down = time.time()
        _sh("ip", "-n", self.robot, "link", "set", self.robot_dev, "down")
        time.sleep(seconds)
        _sh("ip", "-n", self.robot, "link", "set", self.robot_dev, "up")
        return down, time.time()

    def logs(self, n: int = 8) -> str:
        out = []
        for name in self.procs:
            lines = (self.tmp / f"{name}.log").read_text(errors="replace").splitlines()[-n:]
            out.append(f"--- {name}\n" + "\n".join(lines))
        return "\n".join(out)

    def kill_all(self) -> None:
        for p in [*self.helpers, *self.procs.values()]:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in [*self.helpers, *self.procs.values()]:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


@pytest.fixture
def hosts(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[TwoHosts]:
    """The two hosts, up; a test may ask for another time scale and more configuration
    (`@pytest.mark.parametrize("hosts", [(1.0, ("key=value",))], indirect=True)`).

    Every service runs without Zenoh's shared memory, which is on by default between the
    processes of one host, as two network namespaces are: with it the depth frames did not
    cross the veth link at all (0.84 MB crossed for 131 recorded frames). Without it they
    cross as between two machines."""
    time_scale, sets = getattr(request, "param", (TIME_SCALE, ()))
    if os.geteuid() != 0:
        pytest.skip("needs root (ip netns)")
    if not shutil.which("ip"):
        pytest.skip("needs iproute2 (ip)")
    tag = f"{os.getpid() % 10000}{int(time.time() * 1000) % 1000}"
    h = TwoHosts(
        f"lb-robot-{tag}",
        f"lb-laptop-{tag}",
        f"lbr{tag}",
        f"lbl{tag}",
        tmp_path,
        time_scale,
        tuple(sets),
    )
    text = h.zcfg.read_text()
    assert text.count("link: {") == 1, "the laptop config's layout changed"
    h.zcfg = tmp_path / "laptop-client-no-shm.json5"
    h.zcfg.write_text(text.replace("link: {", "shared_memory: { enabled: false },\n    link: {"))
    try:
        _sh("ip", "netns", "add", h.robot)
        _sh("ip", "netns", "add", h.laptop)
        _sh("ip", "link", "add", h.robot_dev, "type", "veth", "peer", "name", h.laptop_dev)
        _sh("ip", "link", "set", h.robot_dev, "netns", h.robot)
        _sh("ip", "link", "set", h.laptop_dev, "netns", h.laptop)
        for ns, dev, addr in (
            (h.robot, h.robot_dev, ROBOT_ADDR),
            (h.laptop, h.laptop_dev, LAPTOP_ADDR),
        ):
            _sh("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _sh("ip", "-n", ns, "link", "set", dev, "up")
            _sh("ip", "-n", ns, "link", "set", "lo", "up")
        router_log = (tmp_path / "router.log").open("ab")
        h.procs["router"] = subprocess.Popen(
            [
                *h.exec_prefix(h.robot),
                sys.executable,
                "-m",
                "leafbot",
                "router",
                "--listen",
                "tcp/0.0.0.0:7447",  # as robot-router.json5: the veth and loopback
                "--zenoh-config",
                str(REPO / "config" / "zenoh" / "robot-router.json5"),
            ],
            stdout=router_log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        router_log.close()
        time.sleep(1.0)
        for name in (*ROBOT_SERVICES, *LAPTOP_SERVICES):
            h.start(name)
        # observers join once every service has declared itself, so each test starts from a
        # system that is up
        h.wait_ready(60.0)
        yield h
    finally:
        h.kill_all()
        # (the pair, where moving an end into its namespace failed, is still in this one)
        _sh("ip", "link", "del", h.robot_dev, check=False)
        for ns in (h.robot, h.laptop):
            _sh("ip", "netns", "del", ns, check=False)


def report(record_property: object, name: str, value: object) -> None:
    print(f"{name}: {value}")
    record_property(name, value)  # type: ignore[operator]


def _tx_bytes(ns: str, dev: str) -> int:
    return int(_sh("ip", "netns", "exec", ns, "cat", f"/sys/class/net/{dev}/statistics/tx_bytes")
               .stdout)  # fmt: skip


def test_a_trial_completes_across_the_link(hosts: TwoHosts, record_property: object) -> None:
    sent_before = _tx_bytes(hosts.robot, hosts.robot_dev)
    t0 = time.monotonic()
    summary = hosts.conduct(trial=1, seed=5)
    assert summary["trial"] == 1
    report(record_property, "trial_s", round(time.monotonic() - t0, 1))
    for name, p in hosts.procs.items():
        assert p.poll() is None, f"{name} exited\n{hosts.logs()}"
    # The depth frames cross the link as they would between two machines: at least the
    # ones the laptop recorded did (with shared memory this fails: 0.84 MB for 131 frames).
    hosts.kill_all()  # the recorder closes its file
    with Recording(hosts.tmp / "laptop.mcap") as r:
        frames = sum(1 for _ in r.messages(keys=[f"**/{keys.CAMERA_DEPTH}"]))
    sent = _tx_bytes(hosts.robot, hosts.robot_dev) - sent_before
    report(record_property, "link_mb_per_recorded_frame", round(sent / 1e6 / max(frames, 1), 2))
    assert frames > 10 and sent > frames * 800_000, (frames, sent)


def test_kill_9_of_each_service_is_seen_within_1_s_and_it_rejoins(
    hosts: TwoHosts, record_property: object
) -> None:
    obs = hosts.observer(hosts.laptop)
    for name in (*ROBOT_SERVICES, *LAPTOP_SERVICES):
        alive = obs.wait(20.0, kind="alive", name=name, up=True)
        assert alive, f"{name} never alive\n{obs.events}\n{obs.garbled}\n{hosts.logs(30)}"
    for name in (*ROBOT_SERVICES, *LAPTOP_SERVICES):
        killed = time.time()
        os.killpg(hosts.procs[name].pid, signal.SIGKILL)
        hosts.procs[name].wait(5)
        gone = obs.wait(5.0, after=killed, kind="alive", name=name, up=False)
        assert gone, f"{name}'s token did not go"
        detect_s = gone["t"] - killed
        report(record_property, f"kill9_{name}_detected_s", round(detect_s, 3))
        assert detect_s < 1.0, name
        restarted = time.time()
        hosts.start(name)
        back = obs.wait(60.0, after=restarted, kind="alive", name=name, up=True)
        assert back, f"{name} did not rejoin\n{hosts.logs()}"
        report(record_property, f"kill9_{name}_rejoined_s", round(back["t"] - restarted, 2))
    for name, p in hosts.procs.items():
        assert p.poll() is None, f"{name} hung or exited after the others were killed"
    assert not obs.garbled, obs.garbled


def test_trial_completes_with_100_ms_latency_and_5_percent_loss(
    hosts: TwoHosts, record_property: object
) -> None:
    for ns, dev in ((hosts.robot, hosts.robot_dev), (hosts.laptop, hosts.laptop_dev)):
        # 100 ms round trip, 5 % loss each way
        netem = ["tc", "qdisc", "add", "dev", dev, "root", "netem", "delay", "50ms", "loss", "5%"]
        done = _sh("ip", "netns", "exec", ns, *netem, check=False)
        if done.returncode != 0:
            pytest.skip(f"netem is not available on this kernel: {done.stderr.strip()}")
    t0 = time.monotonic()
    summary = hosts.conduct(trial=1, seed=6, timeout_s=400.0)
    assert summary["trial"] == 1
    report(record_property, "netem_trial_s", round(time.monotonic() - t0, 1))


def test_link_down_5_s_faults_safely_and_the_system_recovers(
    hosts: TwoHosts, record_property: object
) -> None:
    """The frames cross the link (no shared memory, see `hosts`). Before the robot's router
    dropped what it cannot send on a dead link (`qos.network` in robot-router.json5,
    docs/deploy.md "A dying link") this failed 3 runs of 5 without shared memory: "the
    cutter stayed armed with the orchestrator gone" (the cutter had disarmed 1.0 s after
    the cut, but the router held its status from the robot's own observer over 2 s while it
    waited on the dead laptop sessions), or a laptop session got nothing more on a key after
    it reconnected (perception's frames; the conductor's trial summary). With the rules, 17
    runs of 17 passed (2026-12-24; 8 on the config as shipped): the laptop's old sessions
    gone 3.0 s after the cut, every service back 0.14-2.14 s after the link returned."""
    robot_side = hosts.observer(hosts.robot)
    laptop_side = hosts.observer(hosts.laptop)
    assert robot_side.wait(60.0, kind="armed"), "no cutter status on the robot's side"
    result: list[dict | Exception] = []
    started = time.time()
    trial = threading.Thread(target=lambda: result.append(_try_conduct(hosts)), daemon=True)
    trial.start()
    # wait for the approach, then cut the link: the cutter is armed for the approach and
    # the cut only, and the robot's own observer sees it armed (cutter status at 20 Hz; the
    # laptop's view of the orchestrator's 5 Hz state came up to 0.2 s late, and at time
    # scale 10 the approach, the cut and the retreat take 0.4 s). (Falling back on
    # PERCEIVE, as this did, cut an idle system once: scene 7's trial found no viable leaf
    # in one run of five and ended at once. Scene 32 then did too, once the partly hidden
    # leaves were left out (orchestrator.max_hidden_outline 0.002): its first view had 1-2
    # viable leaves in 5 noise draws of bench capture's view, scene 46's 2-4.)
    armed = robot_side.wait(120.0, after=started, kind="armed", value=True)
    assert armed, f"the trial never armed the cutter: {result}\n{hosts.logs(20)}"
    faults_before = _logged_transitions(hosts, "FAULT")
    resumes_before = _logged_resumes(hosts)
    down, up = hosts.cut_link(5.0)
    # The robot side must not rely on liveliness to learn of the loss in time. Its router
    # drops the laptop's sessions at the 3 s lease now that it drops what it cannot send
    # (2.98-3.01 s after the cut in all 17 runs with the rules); before, Zenoh's close of
    # an expired transport waited on a send of depth frames stuck on the full socket
    # (eclipse-zenoh/zenoh#1896, #1886), and the tokens went only when the laptop's
    # sessions reconnected (5.05-5.9 s after the cut in 19 of 20 runs, not within 8 s in
    # one). What keeps the robot safe are the
    # cutter's and the arm's own heartbeats: once no orchestrator state has come for 1 s the
    # cutter, if armed, disarms, and the arm stops the orchestrator's motion.
    with robot_side.lock:
        armed_at_cut = [e["value"] for e in robot_side.events if e["kind"] == "armed"
                        and e["t"] < down][-1:] == [True]  # fmt: skip
        moving_at_cut = [e["value"] for e in robot_side.events if e["kind"] == "moving"
                         and e["t"] < down][-1:] == [True]  # fmt: skip
    # The cut came during the approach, the cut or the retreat right after: the cutter
    # armed, or the arm moving, or both. At time scale 10 a motion ends by itself within
    # tenths of a second, so this only holds the arm to stopping at all; the heartbeat
    # itself is tested at time scale 1 in tests/integration/test_arm_service.py.
    assert armed_at_cut or moving_at_cut, (
        f"the cut came with the cutter disarmed and the arm still (armed at {armed['t']:.3f},"
        f" cut at {down:.3f}): nothing to check\n{hosts.logs(20)}"
    )
    report(record_property, "link_down_cut_after_armed_s", round(down - armed["t"], 3))
    if moving_at_cut:
        still = robot_side.wait(1.0, after=down, kind="moving", value=False)
        assert still and still["t"] - down < 2.0, (
            f"the arm went on moving with the orchestrator gone\n{hosts.logs(20)}"
        )
        report(record_property, "link_down_arm_still_after_s", round(still["t"] - down, 2))
    if armed_at_cut:
        disarmed = robot_side.wait(1.0, after=down, kind="armed", value=False)
        assert disarmed and disarmed["t"] - down < 2.0, (
            f"the cutter stayed armed with the orchestrator gone\n{hosts.logs(20)}"
        )
        report(record_property, "link_down_cutter_disarmed_after_s", round(disarmed["t"] - down, 2))
    gone = robot_side.wait(20.0, after=down, kind="alive", name="orchestrator", up=False)
    assert gone, f"the robot's router never dropped the laptop's old session\n{hosts.logs(20)}"
    report(record_property, "link_down_orchestrator_gone_after_s", round(gone["t"] - down, 2))
    # every service is back on both sides after the link returns
    for name in (*ROBOT_SERVICES, *LAPTOP_SERVICES):
        back = laptop_side.wait(30.0, after=up, kind="alive", name=name, up=True)
        assert back, f"{name} not back on the laptop's side\n{hosts.logs()}"
    report(record_property, "link_up_all_back_after_s", round(time.time() - up, 2))
    for name, p in hosts.procs.items():
        assert p.poll() is None, f"{name} exited during the outage\n{hosts.logs()}"
    recording = hosts.tmp / "laptop.mcap"
    assert recording.exists() and recording.stat().st_size > 0
    # the orchestrator faulted (safe) and, with every service back, resumed the same trial
    # by itself (orchestrator.resume_after_fault), which then ended normally. The laptop's
    # observer reaches the orchestrator through the robot's router: it sees nothing sent
    # during the outage, and the FAULT state between the link's return and the resume (1 s
    # of settling) may go out before the observer is connected again (seen once in five
    # runs); the orchestrator's own log has every transition either way. The same holds
    # for the resume's HOME: the observer and the orchestrator reconnect each on its own
    # retry schedule, and HOME (a short move at 10x) was over before the observer was back
    # in a CI run, which failed although the trial had resumed. The log decides; the
    # observer, where it saw it, times it.
    fault = laptop_side.wait(1.0, after=down, kind="orch", value="FAULT")
    logged = _logged_transitions(hosts, "FAULT") - faults_before
    assert fault or logged > 0, (
        f"the orchestrator did not fault when the robot went away\n{hosts.logs(20)}"
    )
    deadline = time.monotonic() + 30.0
    while _logged_resumes(hosts) == resumes_before and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _logged_resumes(hosts) > resumes_before, (
        f"the trial did not resume after the link returned\n{hosts.logs(40)}"
    )
    resumed = laptop_side.wait(1.0, after=down, kind="orch", value="HOME")
    if resumed:
        report(record_property, "link_up_trial_resumed_after_s", round(resumed["t"] - up, 2))
    trial.join(200.0)
    assert result and isinstance(result[0], dict), f"the trial did not end: {result}"
    assert not result[0]["ended_because"].startswith("fault"), f"{result[0]}\n{hosts.logs(40)}"
    # and a next trial runs over the restored link
    summary = hosts.conduct(trial=2, seed=8)
    assert summary["trial"] == 2
    assert not robot_side.garbled and not laptop_side.garbled


# At time scale 1 (the arm's heartbeat is in real seconds: at 10x a motion ends before it
# fires), the first leaf cut ends the trial.
@pytest.mark.parametrize("hosts", [(1.0, ("orchestrator.leaves_per_trial=1",))], indirect=True)
def test_a_link_blip_under_the_lease_stops_the_arm_and_the_trial_resumes(
    hosts: TwoHosts, record_property: object
) -> None:
    """A blip of 1.5 s, under the 3 s lease: the arm stops the motion the orchestrator
    commanded once no orchestrator state has come for 1 s; the orchestrator, its states
    back, sees the stop and the gap in the arm's states, faults as a lost link's fault and
    resumes the trial by itself, which then ends as trials do."""
    robot_side = hosts.observer(hosts.robot)
    laptop_side = hosts.observer(hosts.laptop)
    result: list[dict | Exception] = []
    trial = threading.Thread(target=lambda: result.append(_try_conduct(hosts)), daemon=True)
    trial.start()
    offset = laptop_side.wait(150.0, kind="orch", value="OFFSET")
    assert offset, f"the trial never reached an offset move: {result}\n{hosts.logs(20)}"
    moving = robot_side.wait(3.0, after=offset["t"] - 0.5, kind="moving", value=True)
    assert moving, f"the arm did not move to the offset pose\n{hosts.logs(20)}"
    faults_before = _logged_transitions(hosts, "FAULT")
    resumes_before = _logged_resumes(hosts)
    down, up = hosts.cut_link(1.5)
    assert up - down < 2.5, f"the blip took {up - down:.1f} s: not under the 3 s lease"
    still = robot_side.wait(1.0, after=down, kind="moving", value=False)
    assert still and still["t"] - down < 2.0, (
        f"the arm went on moving with no orchestrator state coming\n{hosts.logs(20)}"
    )
    report(record_property, "blip_arm_still_after_s", round(still["t"] - down, 2))
    deadline = time.monotonic() + 30.0
    while _logged_resumes(hosts) == resumes_before and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _logged_transitions(hosts, "FAULT") > faults_before, (
        f"the orchestrator did not fault\n{hosts.logs(40)}"
    )
    assert _logged_resumes(hosts) > resumes_before, (
        f"the trial did not resume after the blip\n{hosts.logs(40)}"
    )
    fault = [line for line in _orchestrator_log(hosts) if "-> FAULT" in line][faults_before]
    report(record_property, "blip_fault", fault.split("-> FAULT", 1)[1].strip()[:200])
    with laptop_side.lock:
        lost = [e["name"] for e in laptop_side.events if e["kind"] == "alive" and not e["up"]
                and e["t"] >= down]  # fmt: skip
    report(record_property, "blip_liveliness_lost", ",".join(lost) or "none")
    # Under the lease no token goes, and the fault is the lost link's. (Were TCP's
    # retransmission back-off after the link's return to outlast the lease on a slow host,
    # the tokens would go and the fault would be a lost service's, resumed the older way:
    # not seen here in 5 runs; the test then says so rather than passing on that path.)
    assert not lost, f"liveliness lost in a 1.5 s blip: {lost}\n{hosts.logs(40)}"
    assert "lost link (" in fault, fault
    trial.join(200.0)
    assert result and isinstance(result[0], dict), f"the trial did not end: {result}"
    assert not result[0]["ended_because"].startswith("fault"), result[0]
    report(record_property, "blip_trial_ended_because", result[0]["ended_because"])


def _orchestrator_log(hosts: TwoHosts) -> list[str]:
    log = hosts.tmp / "orchestrator.log"
    return log.read_text(errors="replace").splitlines() if log.exists() else []


def _logged_transitions(hosts: TwoHosts, to_state: str) -> int:
    """How many transitions to `to_state` the orchestrator's log holds so far."""
    return sum(f"-> {to_state} " in line or line.endswith(f"-> {to_state}")
               for line in _orchestrator_log(hosts))  # fmt: skip


def _logged_resumes(hosts: TwoHosts) -> int:
    """How many resumes after a fault (FAULT -> HOME, "resumed") the orchestrator's log holds."""
    return sum("FAULT" in line and "-> HOME" in line and "resumed" in line
               for line in _orchestrator_log(hosts))  # fmt: skip


# Runs in the laptop namespace: garbage on every key, and garbage queries on every command
# key; prints how many queries got an error reply (not a timeout).
GARBAGE = r"""
import json, sys, time
import zenoh
from leafbot.schemas import keys
from leafbot.services.bus import ZenohSettings, open_session
s = open_session(ZenohSettings(config_file=sys.argv[2], mode="client", connect=(sys.argv[1],)))
blobs = [b"", b"\xc1", b"\x93\x01\x02", b"not msgpack at all", bytes(range(256)) * 40,
         b"\x81\xa4type\xa9NoSuchMsg"]
subjects = [v for k, v in vars(keys).items() if k.isupper() and isinstance(v, str)
            and "/" in v]
for _ in range(5):
    for suffix in subjects:
        for blob in blobs:
            s.put(keys.key("r1", suffix), blob)
    time.sleep(0.05)
errors = {}
for suffix in (keys.ARM_CMD, keys.CUTTER_CMD, keys.ORCHESTRATOR_CMD, keys.WORLD_CMD):
    for reply in s.get(keys.key("r1", suffix), payload=b"\xc1garbage", timeout=5.0):
        errors[suffix] = reply.err is not None
print(json.dumps({"subjects": len(subjects), "error_replies": errors}), flush=True)
s.close()
"""


def test_garbage_on_every_key_is_counted_and_every_service_keeps_serving(
    hosts: TwoHosts, record_property: object
) -> None:
    zcfg = hosts.zcfg
    done = subprocess.run(
        [*hosts.exec_prefix(hosts.laptop), sys.executable, "-c", GARBAGE, ENDPOINT, str(zcfg)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    # every command key answered the garbage query with an error naming the problem
    assert result["error_replies"] == {
        "arm/cmd": True, "cutter/cmd": True, "orchestrator/cmd": True, "world/cmd": True,
    }  # fmt: skip
    # every service that subscribes to something logs the garbage it dropped (the recorder
    # records raw bytes and drops nothing): their logs, until each has or 10 s have passed
    subscribers = ("world", "arm", "cutter", "camera", "perception", "orchestrator")
    dropped: dict[str, int] = {}
    deadline = time.monotonic() + 10.0
    while True:
        for name in (*ROBOT_SERVICES, *LAPTOP_SERVICES):
            assert hosts.procs[name].poll() is None, f"{name} died of garbage\n{hosts.logs()}"
            text = (hosts.tmp / f"{name}.log").read_text(errors="replace")
            dropped[name] = text.count("dropped a bad message")
        if all(dropped[n] > 0 for n in subscribers) or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    report(record_property, "garbage_logged_drops_per_service", dropped)
    for name in subscribers:
        assert dropped[name] > 0, f"{name} logged no dropped messages\n{hosts.logs()}"
    summary = hosts.conduct(trial=1, seed=9)
    assert summary["trial"] == 1


def _try_conduct(hosts: TwoHosts) -> dict | Exception:
    try:
        return hosts.conduct(trial=1, seed=46, timeout_s=180.0)
    except Exception as exc:  # the test says what it expected
        print(f"trial during the outage: {exc!r}"[:300])
        return exc
