"""Depth-frame delivery through a Zenoh router: leafbot's Bus next to raw Zenoh, same run.

``python -m leafbot.bench.bus [--frames N] [--rate-hz 30] [--width 848] [--veth]
[--router-config FILE]``

A router process, a publisher process and a subscriber process (clients of the router, as
the camera and perception are). The publisher sends two interleaved streams at `rate_hz`
each: leafbot's path (build a `DepthFrame`, encode it, `TypedPublisher.put`; the subscriber's
`Bus.subscribe` decodes and validates it) and raw Zenoh (`Publisher.put` of the bytes of one
encoded frame, same size, same congestion control; the subscriber takes the payload's bytes).
Latency is from before the encode (or the raw put) to after the decode (or the bytes), on
the host's clock, which every process shares. The report is p50 / p90 / p99 / max per path,
and leafbot minus raw (the goal: <= 1 ms at p50).

With ``--veth`` (root, `ip`): the router and the publisher run in one network namespace
("robot"), the subscriber in another ("laptop"), joined by a veth pair with addresses from
192.0.2.0/24 (TEST-NET-1, only inside these namespaces); both are removed at the end.
``--router-config FILE`` then measures the veth path again with the router on that Zenoh
config (the robot's, with its `qos.network` rules), and prints the raw p50 ratio of the two.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

RAW_KEY = "bench/raw/camera/depth"
ROBOT = "bench"
STAMP = struct.Struct("<qq")  # seq, send time (UNIX ns): the raw stream's attachment
WARMUP = 10  # frames of each stream left out of the figures
VETH_NET = ("192.0.2.1", "192.0.2.2")  # TEST-NET-1 (RFC 5737), inside our namespaces only
# Set for the veth measurement's processes: Zenoh's shared memory, on by default between
# the processes of one host (and network namespaces are one host), would carry the frames
# around the veth link.
NO_SHM_ENV = "LEAFBOT_BENCH_NO_SHM"


# --- the frames ----------------------------------------------------------------------------


def depth_image(width: int, height: int = 480, seed: int = 0) -> np.ndarray:
    """A plausible depth image (mm): a slanted background, blobs for leaves, noise, holes."""
    import numpy as np

    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:height, 0:width]
    depth = 900.0 + 0.4 * u + 0.2 * v
    for _ in range(40):
        cu, cv, r = rng.uniform(0, width), rng.uniform(0, height), rng.uniform(15, 60)
        blob = (u - cu) ** 2 + (v - cv) ** 2 < r**2
        depth[blob] = rng.uniform(250, 600)
    depth += rng.normal(0.0, 2.0, depth.shape)
    depth[rng.random(depth.shape) < 0.03] = 0
    depth[:, : width // 20] = 0  # the D435i's invalid band on the left
    return np.clip(depth, 0, 65535).astype(np.uint16)


def make_frame(depth: np.ndarray, header: object) -> object:
    from leafbot.schemas import DepthFrame, Intrinsics, NDArray, Pose

    h, w = depth.shape
    return DepthFrame(
        header=header,
        depth=NDArray.from_numpy(depth),
        intrinsics=Intrinsics(fx=425.0, fy=425.0, cx=w / 2, cy=h / 2, width=w, height=h),
        camera_pose=Pose(position=(0.2, -0.25, 0.5)),
    )


# --- the two client roles ----------------------------------------------------------------------


def _bus(endpoint: str, service: str) -> object:
    from leafbot.services.bus import Bus, ZenohSettings

    extra: dict[str, object] = {"connect/timeout_ms": 10000}
    if os.environ.get(NO_SHM_ENV):  # as two hosts: no shared memory between the sessions
        extra["transport/shared_memory/enabled"] = False
    settings = ZenohSettings(mode="client", connect=(endpoint,), extra=extra)
    return Bus.open(settings, ROBOT, service)


def run_subscriber(endpoint: str, frames: int, timeout_s: float) -> int:
    """Collect latencies of both streams; print them as one JSON line on stdout."""
    from leafbot.schemas import DepthFrame, keys

    latencies: dict[str, list[float]] = {"raw": [], "leafbot": []}
    done = threading.Event()
    lock = threading.Lock()

    def record(path: str, sent_ns: int) -> None:
        ms = (time.time_ns() - sent_ns) / 1e6
        with lock:
            latencies[path].append(ms)
            if all(len(v) >= frames for v in latencies.values()):
                done.set()

    def on_raw(sample: object) -> None:
        sample.payload.to_bytes()  # type: ignore[attr-defined]
        _seq, sent_ns = STAMP.unpack(sample.attachment.to_bytes())  # type: ignore[attr-defined]
        record("raw", sent_ns)

    def on_frame(frame: DepthFrame) -> None:
        record("leafbot", frame.header.stamp_ns)

    with _bus(endpoint, "bench-subscriber") as bus:  # type: ignore[attr-defined]
        bus.subscribe(keys.CAMERA_DEPTH, DepthFrame, on_frame)
        bus.subscribe_raw(RAW_KEY, on_raw)
        print("ready", flush=True)
        done.wait(timeout_s)
        with lock:
            result = {k: list(v) for k, v in latencies.items()}
        result["decode_errors"] = bus.stats.total_decode_errors()
    print(json.dumps(result), flush=True)
    return 0


def run_publisher(endpoint: str, frames: int, rate_hz: float, width: int) -> int:
    """Send `frames` of each stream at `rate_hz` each, interleaved half a period apart."""
    import zenoh

    from leafbot.schemas import ENCODING, encode, keys

    depth = depth_image(width)
    with _bus(endpoint, "bench-publisher") as bus:  # type: ignore[attr-defined]
        pub = bus.publisher(keys.CAMERA_DEPTH)
        payload = encode(make_frame(depth, pub.header("camera")))
        raw = bus.session.declare_publisher(
            RAW_KEY, encoding=ENCODING, congestion_control=zenoh.CongestionControl.BLOCK
        )
        time.sleep(1.0)  # let the router propagate the subscriber's interest
        half_period = 0.5 / rate_hz
        next_t = time.perf_counter()
        for i in range(2 * frames):
            next_t += half_period
            if i % 2 == 0:
                raw.put(payload, attachment=STAMP.pack(i // 2, time.time_ns()))
            else:
                pub.put(make_frame(depth, pub.header("camera")))
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        time.sleep(0.5)
        raw.undeclare()
    print(json.dumps({"payload_bytes": len(payload)}), flush=True)
    return 0


# --- the conductor -------------------------------------------------------------------------------


@dataclass
class Stats:
    count: int
    p50: float
    p90: float
    p99: float
    max: float

    @classmethod
    def of(cls, ms: Sequence[float]) -> Stats:
        import numpy as np

        a = np.asarray(ms[WARMUP:] if len(ms) > 2 * WARMUP else ms, dtype=float)
        if a.size == 0:
            return cls(0, float("nan"), float("nan"), float("nan"), float("nan"))
        p50, p90, p99 = np.percentile(a, [50, 90, 99])
        return cls(int(a.size), float(p50), float(p90), float(p99), float(a.max()))


def _free_port(host: str = "127.0.0.1") -> int:
    import socket

    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _spawn(prefix: list[str], args: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*prefix, sys.executable, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1", **({NO_SHM_ENV: "1"} if prefix else {})),
    )


def _role_args(role: str, endpoint: str, frames: int, rate_hz: float) -> list[str]:
    args = ["-m", "leafbot.bench.bus", "--role", role, "--connect", endpoint]
    return [*args, "--frames", str(frames), "--rate-hz", str(rate_hz)]


def _sh(*cmd: str) -> None:
    subprocess.run(cmd, check=True, capture_output=True, text=True)


@dataclass(frozen=True)
class Veth:
    """Two network namespaces joined by a veth pair (see `veth_namespaces`)."""

    robot: str  # namespace names
    laptop: str
    robot_dev: str  # each one's end of the pair
    laptop_dev: str
    robot_addr: str = VETH_NET[0]

    @property
    def robot_prefix(self) -> list[str]:
        return ["ip", "netns", "exec", self.robot]

    @property
    def laptop_prefix(self) -> list[str]:
        return ["ip", "netns", "exec", self.laptop]


@contextmanager
def veth_namespaces() -> Iterator[Veth]:
    """Two namespaces joined by a veth pair with addresses from `VETH_NET`, removed after."""
    tag = f"{os.getpid() % 100000}"
    robot, laptop = f"lbb-robot-{tag}", f"lbb-laptop-{tag}"
    a, b = f"lbb{tag}a", f"lbb{tag}b"
    try:
        _sh("ip", "netns", "add", robot)
        _sh("ip", "netns", "add", laptop)
        _sh("ip", "link", "add", a, "type", "veth", "peer", "name", b)
        _sh("ip", "link", "set", a, "netns", robot)
        _sh("ip", "link", "set", b, "netns", laptop)
        for ns, dev, addr in ((robot, a, VETH_NET[0]), (laptop, b, VETH_NET[1])):
            _sh("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _sh("ip", "-n", ns, "link", "set", dev, "up")
            _sh("ip", "-n", ns, "link", "set", "lo", "up")
        yield Veth(robot, laptop, a, b)
    finally:
        for ns in (robot, laptop):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def measure(
    frames: int,
    rate_hz: float,
    width: int,
    robot_prefix: list[str],
    laptop_prefix: list[str],
    host: str,
    router_config: str | None = None,
) -> dict:
    port = _free_port() if not robot_prefix else 7447
    endpoint = f"tcp/{host}:{port}"
    procs: list[subprocess.Popen[str]] = []
    router_args = ["-m", "leafbot", "router", "--listen", endpoint]
    if router_config:
        router_args += ["--zenoh-config", router_config]
    try:
        router = _spawn(robot_prefix, router_args)
        procs.append(router)
        _wait_for_line(router, "listening", 20.0, stream="stderr")
        sub = _spawn(
            laptop_prefix,
            [*_role_args("sub", endpoint, frames, rate_hz)],
        )
        procs.append(sub)
        _wait_for_line(sub, "ready", 30.0)
        pub = _spawn(
            robot_prefix,
            [*_role_args("pub", endpoint, frames, rate_hz), "--width", str(width)],
        )
        procs.append(pub)
        pub_out, pub_err = pub.communicate(timeout=frames / rate_hz + 60)
        if pub.returncode != 0:
            raise RuntimeError(f"publisher failed:\n{pub_err[-2000:]}")
        sub_out, sub_err = sub.communicate(timeout=30)
        if sub.returncode != 0:
            raise RuntimeError(f"subscriber failed:\n{sub_err[-2000:]}")
        result = json.loads(sub_out.strip().splitlines()[-1])
        result.update(json.loads(pub_out.strip().splitlines()[-1]))
        return result
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)


def _wait_for_line(
    proc: subprocess.Popen[str], text: str, timeout_s: float, stream: str = "stdout"
) -> None:
    pipe = proc.stdout if stream == "stdout" else proc.stderr
    assert pipe is not None
    found = threading.Event()
    seen: list[str] = []

    def read() -> None:
        for line in pipe:
            seen.append(line)
            if text in line:
                found.set()
                break

    threading.Thread(target=read, daemon=True).start()
    if not found.wait(timeout_s):
        proc.kill()
        raise RuntimeError(f"no {text!r} from {proc.args} in {timeout_s:.0f} s:\n{''.join(seen)}")


def report(where: str, result: dict, frames: int, rate_hz: float) -> dict:
    raw, lb = Stats.of(result["raw"]), Stats.of(result["leafbot"])
    print(
        f"\n{where}: {result['payload_bytes'] / 1e3:.0f} kB frames, {rate_hz:g} Hz per path, "
        f"{frames} frames each ({WARMUP} warm-up left out)"
    )
    print(f"  {'path':<26}{'n':>5}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'max ms':>9}{'lost':>6}")
    for name, s, got in (
        ("raw zenoh put/subscribe", raw, result["raw"]),
        ("leafbot Bus", lb, result["leafbot"]),
    ):
        print(
            f"  {name:<26}{s.count:>5}{s.p50:>9.2f}{s.p90:>9.2f}{s.p99:>9.2f}{s.max:>9.2f}"
            f"{frames - len(got):>6}"
        )
    d50, d99 = lb.p50 - raw.p50, lb.p99 - raw.p99
    verdict = "meets" if d50 <= 1.0 else "misses"
    print(
        f"  leafbot - raw: p50 {d50:+.2f} ms, p99 {d99:+.2f} ms; ratio p50 {lb.p50 / raw.p50:.2f}x "
        f"({verdict} the goal of <= 1 ms added at p50); decode errors {result['decode_errors']}"
    )
    return {
        "where": where,
        "payload_bytes": result["payload_bytes"],
        "raw": raw.__dict__,
        "leafbot": lb.__dict__,
        "added_p50_ms": d50,
        "added_p99_ms": d99,
        "lost": {"raw": frames - len(result["raw"]), "leafbot": frames - len(result["leafbot"])},
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of `leafbot bench bus` (and of ``python -m leafbot.bench.bus``)."""
    p.add_argument("--frames", type=int, default=300, help="frames per path (default 300)")
    p.add_argument("--rate-hz", type=float, default=30.0, help="rate of each path (default 30)")
    p.add_argument("--width", type=int, default=848, choices=(848, 640), help="image width")
    p.add_argument("--veth", action="store_true", help="also across a veth link (root, ip)")
    p.add_argument(
        "--router-config",
        metavar="FILE",
        help="with --veth: across the link again with the router on this Zenoh config "
        "(e.g. config/zenoh/robot-router.json5), in the same run",
    )
    p.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    p.add_argument("--role", choices=("sub", "pub"), help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)


def run(args: argparse.Namespace) -> int:
    if args.role == "sub":
        return run_subscriber(args.connect, args.frames, args.frames / args.rate_hz + 20)
    if args.role == "pub":
        return run_publisher(args.connect, args.frames, args.rate_hz, args.width)

    print(f"leafbot bench bus: {os.cpu_count()} CPUs, python {sys.version.split()[0]}")
    results = []
    one_host = measure(args.frames, args.rate_hz, args.width, [], [], "127.0.0.1")
    results.append(report("one host (loopback router)", one_host, args.frames, args.rate_hz))
    if args.veth:
        if os.geteuid() != 0:
            print("\nveth: skipped (needs root for ip netns)")
        else:
            with veth_namespaces() as net:
                robot, laptop, host = net.robot_prefix, net.laptop_prefix, net.robot_addr
                across = measure(args.frames, args.rate_hz, args.width, robot, laptop, host)
                where = "across a veth link (robot ns -> laptop ns)"
                results.append(report(where, across, args.frames, args.rate_hz))
                if args.router_config:
                    conf = os.path.abspath(args.router_config)
                    with_conf = measure(
                        args.frames, args.rate_hz, args.width, robot, laptop, host, conf
                    )
                    where = f"across the veth link, router on {args.router_config}"
                    results.append(report(where, with_conf, args.frames, args.rate_hz))
                    base, other = results[-2]["raw"]["p50"], results[-1]["raw"]["p50"]
                    print(f"  raw p50 with / without that router config: {other / base:.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    doc = (__doc__ or "").split("\n")[0]
    p = argparse.ArgumentParser(prog="python -m leafbot.bench.bus", description=doc)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
