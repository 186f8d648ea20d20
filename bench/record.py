"""`leafbot bench record`: the recorder against the `mcap` writer alone, replay speed, loss.

1. Throughput: the same messages (30 Hz 848x480 depth frames and every other key at its
   rate) written by the recorder's path (queue, writer thread, header decode, channels,
   schemas) and by a bare `mcap` Writer with the same chunking and compression.
   Goal: recorder / writer >= 0.8.
2. Replay: a recording of that traffic replayed unthrottled (`--max-speed`) through a
   Zenoh router to a subscriber that counts what arrives. Goal: >= 20x real time.
3. Loss: a real recorder process and a publisher on a loopback router for `--duration`
   seconds (600 for the issue's 10-minute figure); messages are counted on both sides.
   Goal: 0 lost.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

#: Keys and rates of the traffic (suffix, Hz) besides the 30 Hz depth stream.
OTHER_RATES_HZ = {
    "arm/state": 25.0,
    "cutter/status": 10.0,
    "orchestrator/state": 2.0,
    "perception/candidates": 1.5,
    "world/truth": 2.0,
}


def _header(seq: int, source: str, stamp_ns: int | None = None):
    from leafbot.schemas import Header

    return Header(stamp_ns=stamp_ns or time.time_ns(), seq=seq, frame_id="base", source=source)


class Traffic:
    """Realistic messages of every key, encoded fresh for each call (new header)."""

    def __init__(self, width: int = 848, height: int = 480, seed: int = 0) -> None:
        from leafbot.schemas import Intrinsics, NDArray, Pose

        rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0:height, 0:width]
        base = 300 + 60 * np.sin(xx / 40.0) * np.cos(yy / 30.0)  # a canopy-like surface, mm
        self.depth_frames = [
            NDArray.from_numpy(
                (base + rng.normal(0, 2.0, base.shape)).clip(0, 65535).astype(np.uint16)
            )
            for _ in range(4)
        ]
        self.intr = Intrinsics(fx=424.0, fy=424.0, cx=424.0, cy=240.0, width=width, height=height)
        self.pose = Pose(position=(0.4, 0.0, 0.5), orientation=(0.0, 0.0, 0.0, 1.0))
        self.seq: Counter[str] = Counter()

    def encode(self, suffix: str, stamp_ns: int | None = None) -> bytes:
        from leafbot.schemas import (
            ArmState,
            CutterStatus,
            DepthFrame,
            LeafCandidate,
            LeafCandidates,
            LeafTruth,
            OrchestratorState,
            WorldTruth,
            encode,
        )

        self.seq[suffix] += 1
        n = self.seq[suffix]
        h = _header(n, suffix.split("/")[0], stamp_ns)
        if suffix == "camera/depth":
            m = DepthFrame(
                header=h,
                depth=self.depth_frames[n % len(self.depth_frames)],
                intrinsics=self.intr,
                camera_pose=self.pose,
            )
        elif suffix == "arm/state":
            m = ArmState(header=h, joints_rad=[0.1] * 6, tool_pose=self.pose, moving=False)
        elif suffix == "cutter/status":
            m = CutterStatus(
                header=h,
                state="SAFE",
                armed=False,
                switch_armed=True,
                gate_pulse_us=1500,
                gates_closed=False,
                cut_count=0,
            )
        elif suffix == "orchestrator/state":
            m = OrchestratorState(header=h, state="PERCEIVE", trial=1, attempt=n)
        elif suffix == "perception/candidates":
            c = LeafCandidate(
                candidate_id=0,
                pose_camera=self.pose,
                pose_base=self.pose,
                size_m=(0.09, 0.05, 0.005),
                points=500,
                score=0.7,
            )
            m = LeafCandidates(
                header=h,
                frame_seq=n,
                frame_stamp_ns=h.stamp_ns,
                camera_pose=self.pose,
                method="paper",
                candidates=[c] * 20,
                timing_ms={"total": 1500.0},
            )
        elif suffix == "world/truth":
            leaf = LeafTruth(
                leaf_id=1,
                centre_m=(0.4, 0.0, 0.5),
                normal=(0.0, 0.0, 1.0),
                axis=(1.0, 0.0, 0.0),
                length_m=0.09,
                width_m=0.05,
                petiole_base_m=(0.35, 0.0, 0.5),
                blade_start_m=(0.36, 0.0, 0.5),
            )
            m = WorldTruth(
                header=h, scene_seed=1, crop="avocado", leaves=[leaf] * 80, removed_ids=[]
            )
        else:
            raise KeyError(suffix)
        return encode(m)

    def schedule(self, duration_s: float, depth_hz: float = 30.0) -> Iterator[tuple[float, str]]:
        """(time offset s, suffix) of every message of `duration_s` seconds, in time order."""
        rates = {"camera/depth": depth_hz, **OTHER_RATES_HZ}
        events = []
        for suffix, hz in rates.items():
            k = np.arange(0.0, duration_s, 1.0 / hz)
            events += [(float(t), suffix) for t in k]
        events.sort()
        return iter(events)


def _progress(label: str, done: float, total: float) -> None:
    pct = 100.0 * done / total if total else 100.0
    sys.stderr.write(f"\r  {label}: {pct:5.1f}%   ")
    sys.stderr.flush()
    if done >= total:
        sys.stderr.write("\n")


# --- 1. throughput ------------------------------------------------------------------------


def bench_throughput(out_dir: Path, seconds: float, compression: str) -> dict[str, float]:
    from mcap.writer import Writer

    from leafbot.services.recorder.service import Recorder
    from leafbot.services.recorder.writer import COMPRESSION, SessionWriter

    traffic = Traffic()
    t0_ns = time.time_ns()
    msgs = [
        (f"leafbot/r1/{s}", traffic.encode(s, t0_ns + int(t * 1e9)), t0_ns + int(t * 1e9))
        for t, s in traffic.schedule(seconds)
    ]
    total_bytes = sum(len(p) for _, p, _ in msgs)

    # the bare mcap writer: channels registered up front, no decoding, one thread
    path = out_dir / "bare.mcap"
    t = time.perf_counter()
    with path.open("wb") as f:
        w = Writer(f, chunk_size=4 * 1024 * 1024, compression=COMPRESSION[compression])
        w.start(profile="leafbot", library="bench")
        sid = w.register_schema("x", "jsonschema", b"{}")
        cids: dict[str, int] = {}
        for key, payload, log_ns in msgs:
            cid = cids.get(key)
            if cid is None:
                cid = cids[key] = w.register_channel(key, "msgpack", sid)
            w.add_message(cid, log_ns, payload, log_ns)
        w.finish()
    bare_s = time.perf_counter() - t
    _progress("throughput", 1, 2)

    # the recorder: on_payload -> queue -> writer thread -> SessionWriter, closed file
    path = out_dir / "recorder.mcap"
    t = time.perf_counter()
    rec = Recorder(SessionWriter(path, compression=compression), exclude=[])
    for key, payload, _ in msgs:
        rec.on_payload(key, payload)
    rec.close()
    rec_s = time.perf_counter() - t
    _progress("throughput", 2, 2)
    n = len(msgs)
    return {
        "messages": n,
        "mb": total_bytes / 1e6,
        "bare_mb_s": total_bytes / 1e6 / bare_s,
        "bare_msgs_s": n / bare_s,
        "recorder_mb_s": total_bytes / 1e6 / rec_s,
        "recorder_msgs_s": n / rec_s,
        "ratio": bare_s / rec_s,
    }


# --- 2. replay speed ------------------------------------------------------------------------


def _router():
    from leafbot.demo import free_port
    from leafbot.router import open_router

    ep = f"tcp/127.0.0.1:{free_port()}"
    return ep, open_router(ep)


def bench_replay(out_dir: Path, seconds: float, compression: str = "lz4") -> dict[str, float]:
    import zenoh

    from leafbot.schemas import ENCODING
    from leafbot.services.bus import Bus, ZenohSettings
    from leafbot.services.recorder.replay import ReplayOptions, replay
    from leafbot.services.recorder.writer import SessionWriter

    traffic = Traffic()
    path = out_dir / "replay-src.mcap"
    t0_ns = time.time_ns()
    with SessionWriter(path, compression=compression) as w:
        for t, s in traffic.schedule(seconds):
            ns = t0_ns + int(t * 1e9)
            w.write(f"leafbot/r1/{s}", traffic.encode(s, ns), ns)
    ep, router = _router()
    got = Counter()
    try:
        with (
            Bus.open(ZenohSettings(mode="client", connect=(ep,)), "r1", "bench-sub") as sub,
            Bus.open(ZenohSettings(mode="client", connect=(ep,)), "r1", "bench-replay") as pub,
        ):
            sub.subscribe_raw("leafbot/**", lambda s: got.update([str(s.key_expr)]))
            time.sleep(0.5)
            pubs: dict[str, zenoh.Publisher] = {}

            def publish(key: str, payload: bytes) -> None:
                p = pubs.get(key)
                if p is None:
                    p = pubs[key] = pub.session.declare_publisher(
                        key, encoding=ENCODING, congestion_control=zenoh.CongestionControl.BLOCK
                    )
                p.put(payload)

            stats = replay(
                path,
                publish,
                ReplayOptions(rate=float("inf")),
                progress=lambda st, pos, tot, _p: _progress("replay", pos, tot),
            )
            deadline = time.monotonic() + 10
            while sum(got.values()) < stats.messages and time.monotonic() < deadline:
                time.sleep(0.05)
    finally:
        router.close()
    return {
        "span_s": stats.span_s,
        "wall_s": stats.wall_s,
        "speed": stats.speed,
        "mb_s": stats.bytes / 1e6 / stats.wall_s,
        "sent": stats.messages,
        "received": sum(got.values()),
    }


# --- 3. loss --------------------------------------------------------------------------------


def bench_loss(out_dir: Path, duration_s: float) -> dict:
    from leafbot.schemas import keys
    from leafbot.services.bus import Bus, ZenohSettings
    from leafbot.services.recorder.reading import Recording

    ep, router = _router()
    out = out_dir / "loss.mcap"
    cmd = [
        sys.executable,
        "-m",
        "leafbot",
        "recorder",
        "--set",
        f'zenoh.connect=["{ep}"]',
        "--set",
        f'recorder.out="{out}"',
        "--set",
        'log_level="warning"',
    ]
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, env=dict(os.environ, PYTHONUNBUFFERED="1")
    )
    sent: Counter[str] = Counter()
    try:
        with Bus.open(ZenohSettings(mode="client", connect=(ep,)), "r1", "bench-pub") as bus:
            alive = threading.Event()
            bus.watch_alive(lambda name, up: alive.set() if name == "recorder" and up else None)
            if not alive.wait(60):
                raise RuntimeError("the recorder did not come alive in 60 s")
            time.sleep(0.5)  # its subscriber is declared before its liveliness token
            traffic = Traffic()
            pubs = {s: bus.publisher(s) for s in ("camera/depth", *OTHER_RATES_HZ)}
            t0 = time.monotonic()
            last = 0.0
            for t, s in traffic.schedule(duration_s):
                delay = t0 + t - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                pubs[s].put_bytes(traffic.encode(s))
                sent[keys.key("r1", s)] += 1
                if t - last >= 1.0:
                    last = t
                    _progress(f"loss ({duration_s:.0f} s)", t, duration_s)
            _progress(f"loss ({duration_s:.0f} s)", duration_s, duration_s)
            behind_s = time.monotonic() - t0 - duration_s
            time.sleep(1.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(120)
        except subprocess.TimeoutExpired:
            proc.kill()
        router.close()
    recorded: Counter[str] = Counter()
    with Recording(out) as rec:
        for r in rec.messages():
            recorded[r.key] += 1
    per_key = {k: {"sent": sent[k], "recorded": recorded.get(k, 0)} for k in sorted(sent)}
    return {
        "duration_s": duration_s,
        "sent": sum(sent.values()),
        "recorded": sum(recorded[k] for k in sent),
        "lost": sum(max(0, sent[k] - recorded.get(k, 0)) for k in sent),
        "publisher_behind_s": behind_s,
        "per_key": per_key,
        "file_mb": out.stat().st_size / 1e6,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--duration", type=float, default=20.0, help="loss run seconds (600 for the full figure)"
    )
    p.add_argument(
        "--seconds", type=float, default=10.0, help="seconds of traffic for throughput and replay"
    )
    p.add_argument(
        "--compression",
        choices=("zstd", "lz4", "none"),
        default="lz4",
        help="chunk compression (default lz4, the recorder's default)",
    )
    p.add_argument(
        "--only", choices=("throughput", "replay", "loss"), action="append", help="run only these"
    )


def run(args: argparse.Namespace) -> int:
    parts = args.only or ["throughput", "replay", "loss"]
    ok = True
    with tempfile.TemporaryDirectory(prefix="leafbot-bench-record-") as tmp:
        d = Path(tmp)
        print(f"leafbot bench record: 848x480 depth at 30 Hz + {len(OTHER_RATES_HZ)} other keys")
        if "throughput" in parts:
            r = bench_throughput(d, args.seconds, args.compression)
            print(
                f"throughput ({r['messages']} messages, {r['mb']:.0f} MB, {args.compression}):\n"
                f"  mcap writer alone  {r['bare_mb_s']:8.1f} MB/s {r['bare_msgs_s']:9.0f} msgs/s\n"
                f"  leafbot recorder   {r['recorder_mb_s']:8.1f} MB/s "
                f"{r['recorder_msgs_s']:9.0f} msgs/s\n"
                f"  ratio              {r['ratio']:8.2f}   (goal >= 0.8)"
            )
            ok &= r["ratio"] >= 0.8
        if "replay" in parts:
            r = bench_replay(d, args.seconds, args.compression)
            print(
                f"replay --max-speed ({r['span_s']:.1f} s recorded, {args.compression}):\n"
                f"  {r['wall_s']:.2f} s wall, {r['speed']:.1f}x real time, {r['mb_s']:.0f} MB/s; "
                f"received {r['received']}/{r['sent']}   (goal >= 20x)"
            )
            ok &= r["speed"] >= 20
        if "loss" in parts:
            r = bench_loss(d, args.duration)
            print(
                f"loss over {r['duration_s']:.0f} s (recorder process, loopback router, "
                f"{r['file_mb']:.0f} MB file):\n  sent {r['sent']}, recorded {r['recorded']}, "
                f"lost {r['lost']}   (goal 0); publisher fell behind by "
                f"{r['publisher_behind_s']:.2f} s"
            )
            for k, v in r["per_key"].items():
                print(f"    {k:<36} sent {v['sent']:>7} recorded {v['recorded']:>7}")
            ok &= r["lost"] == 0
    print("all goals met" if ok else "some goals missed")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="leafbot bench record", description=__doc__.split("\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
