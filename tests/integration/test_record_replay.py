"""Recorder and replay as real processes on a loopback Zenoh router, files read back."""

from __future__ import annotations

import signal
import subprocess
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from leafbot.schemas import ArmState, LeafCandidates, decode, encode, keys
from leafbot.services.bus import Bus, ZenohSettings
from leafbot.services.recorder import synthetic
from leafbot.services.recorder.diff import diff
from leafbot.services.recorder.reading import Recording
from leafbot.services.recorder.recover import recover
from leafbot.services.recorder.service import Recorder
from leafbot.services.recorder.writer import SessionWriter

pytestmark = pytest.mark.integration


def _bus(ep: str, name: str) -> Bus:
    return Bus.open(ZenohSettings(mode="client", connect=(ep,)), "r1", name)


def _wait_alive(bus: Bus, service: str, proc: subprocess.Popen, timeout_s: float = 60) -> None:
    up = threading.Event()
    bus.watch_alive(lambda name, alive: up.set() if name == service and alive else None)
    deadline = time.monotonic() + timeout_s
    while not up.wait(0.2):
        assert proc.poll() is None, f"{service} exited with {proc.returncode}"
        assert time.monotonic() < deadline, f"{service} not alive in {timeout_s} s"
    time.sleep(0.3)


def _start(cmd: list[str], env: dict, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env
    )


def _publish(bus: Bus, frames: int) -> Counter[str]:
    sent: Counter[str] = Counter()
    depth = bus.publisher(keys.CAMERA_DEPTH)
    arm = bus.publisher(keys.ARM_STATE)
    for i in range(frames):
        now = time.time_ns()
        depth.put(synthetic.leaf_frame(i + 1, now, noise_mm=3.0, seed=i))
        arm.put(synthetic.arm_state(i + 1, now))
        sent[depth.key] += 1
        sent[arm.key] += 1
        time.sleep(1 / 30)
    return sent


def _reap(proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """Stop `proc` (SIGTERM, then SIGKILL after `timeout_s`): a failing test leaves none."""
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def test_recorder_counts_both_sides_and_sigkill_leaves_a_recoverable_file(
    router: str, tmp_path: Path, leafbot_cmd: list[str], child_env: dict
) -> None:
    def recorder(out: Path) -> subprocess.Popen:
        return _start(
            [
                *leafbot_cmd,
                "record",
                "--connect",
                router,
                "--out",
                str(out),
                "--set",
                "recorder.chunk_size_bytes=262144",
            ],
            child_env,
            tmp_path / f"{out.stem}.log",
        )

    finished, killed = tmp_path / "finished.mcap", tmp_path / "killed.mcap"
    with _bus(router, "test") as bus:
        proc = recorder(finished)
        try:
            _wait_alive(bus, "recorder", proc)
            sent = _publish(bus, 30)
            time.sleep(0.5)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(30) == 0
        finally:
            _reap(proc)

        proc = recorder(killed)
        try:
            _wait_alive(bus, "recorder", proc, timeout_s=60)
            _publish(bus, 30)
            time.sleep(1.5)  # the writer flushes complete chunks every 0.5 s
        finally:
            proc.kill()  # SIGKILL
            proc.wait(10)

    with finished.open("rb") as f:
        reader = make_reader(f)
        recorded = Counter(ch.topic for _, ch, _ in reader.iter_messages())
    assert recorded == sent  # nothing lost

    with Recording(killed) as rec:
        readable = sum(1 for _ in rec.messages())
        assert not rec.finished and rec.damage is not None
    assert readable > 0
    result = recover(killed)
    assert result.messages == readable
    with result.out.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        assert sum(1 for _ in reader.iter_messages()) == readable


def test_replayed_camera_gives_fresh_candidates_and_two_runs_diff_clean(
    router: str, tmp_path: Path, leafbot_cmd: list[str], child_env: dict
) -> None:
    src = tmp_path / "field.mcap"
    t0 = time.time_ns() - 3_600 * 10**9  # an hour ago
    stamps = []
    with SessionWriter(src) as w:
        for i in range(4):
            t = t0 + i * 300_000_000
            stamps.append(t)
            w.write("leafbot/r1/camera/depth", encode(synthetic.leaf_frame(i + 1, t)), t)
            w.write("leafbot/r1/arm/state", encode(synthetic.arm_state(i + 1, t)), t)
    perception = _start(
        # at debug it logs each frame it answers: a failure shows which it never got
        [*leafbot_cmd, "perception", "--connect", router, "--set", 'log_level="debug"'],
        child_env,
        tmp_path / "perception.log",
    )
    runs = [tmp_path / "run-a.mcap", tmp_path / "run-b.mcap"]
    try:
        with _bus(router, "test") as bus:
            _wait_alive(bus, "perception", perception, timeout_s=60)
            for out in runs:
                rec = Recorder(SessionWriter(out), exclude=[])
                sub = bus.subscribe_raw(f"leafbot/r1/{keys.PERCEPTION_CANDIDATES}", rec.on_sample)
                started = time.time_ns()
                done = subprocess.run(
                    [
                        *leafbot_cmd,
                        "replay",
                        str(src),
                        "--keys",
                        "**/camera/**",
                        "--connect",
                        router,
                        "--quiet",
                        "--rate",
                        # frames 1.2 s apart: perception keeps up on a loaded machine (at
                        # 0.6 s it once skipped one, load average 4 on 2 cores: the newest
                        # frame wins, as it should)
                        "0.25",
                    ],
                    capture_output=True,
                    text=True,
                    timeout=60,
                    env=child_env,
                    stdin=subprocess.DEVNULL,
                )
                assert done.returncode == 0, done.stderr
                assert "replayed 4 messages" in done.stderr
                deadline = time.monotonic() + 20
                while rec.received < 4 and time.monotonic() < deadline:
                    time.sleep(0.1)
                sub.undeclare()
                rec.close()
                with Recording(out) as r:
                    msgs = [decode(m.data, LeafCandidates) for m in r.messages()]
                # on a failure: which frames came back, and what perception said it
                # skipped (a frame replaced by a newer one before it was processed);
                # the replay says which keys no subscriber had matched when it began
                came = [
                    (stamps.index(m.frame_stamp_ns) if m.frame_stamp_ns in stamps else None,
                     m.dropped_frames)
                    for m in msgs
                ]  # fmt: skip
                log = (tmp_path / "perception.log").read_text()[-2000:]
                state = "running" if perception.poll() is None else f"exited {perception.poll()}"
                why = (
                    f"{out.name}: (frame, dropped so far) {came}; perception {state}\n"
                    f"{done.stderr[-2000:]}{log}"
                )
                assert rec.received == 4, why
                assert [m.frame_stamp_ns for m in msgs] == stamps, why
                for m in msgs:  # fresh: made now by the live perception, for recorded frames
                    assert m.header.source == "perception" and m.header.stamp_ns > started
                    assert len(m.candidates) == 3 and not m.error
    finally:
        perception.send_signal(signal.SIGTERM)
        _reap(perception, 20)

    (d,) = diff(*runs, keys=["**/perception/candidates"])
    assert d.paired == 4 and d.only_a == d.only_b == 0
    assert d.matched == 12 and d.position_mm["max"] == pytest.approx(0.0, abs=1e-9)
    proc = subprocess.run(
        [*leafbot_cmd, "mcap", "diff", *map(str, runs), "--keys", "**/perception/candidates"],
        capture_output=True,
        text=True,
        timeout=60,
        env=child_env,
    )
    assert proc.returncode == 0 and "no differences" in proc.stdout, proc.stdout + proc.stderr


def test_replay_skips_a_recorded_topic_that_is_no_zenoh_key_and_sends_the_rest(
    router: str, tmp_path: Path, leafbot_cmd: list[str], child_env: dict
) -> None:
    src = tmp_path / "odd.mcap"
    t0 = time.time_ns()
    with SessionWriter(src) as w:
        for i in range(3):
            t = t0 + i * 10_000_000
            w.write("/arm/state", encode(synthetic.arm_state(i + 1, t)), t)  # (ROS-style)
            w.write("leafbot/r1/arm/state", encode(synthetic.arm_state(i + 1, t)), t)
    got: list[int] = []
    with _bus(router, "test") as bus:
        bus.subscribe(keys.ARM_STATE, ArmState, lambda m: got.append(m.header.seq))
        done = subprocess.run(
            [*leafbot_cmd, "replay", str(src), "--connect", router, "--quiet", "--max-speed"],
            capture_output=True,
            text=True,
            timeout=120,
            env=child_env,
        )
        deadline = time.monotonic() + 5.0
        while len(got) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
    assert done.returncode == 0, done.stderr
    assert done.stderr.count("skipping '/arm/state', not a Zenoh key") == 1
    assert got == [1, 2, 3]
