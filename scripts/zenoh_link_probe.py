"""Plain-Zenoh probe of a robot-laptop link that is cut or rate-limited (root, `ip netns`).

docs/deploy.md ("A dying link") quotes its runs. Two network namespaces joined by a veth
pair, no shared memory. The robot side: a router on a Zenoh config (default
`config/zenoh/robot-router.json5`), a "camera" client putting 800 kB at 15 Hz, an "arm"
client putting 200 B at 20 Hz, a "world" client putting 100 B every 2 s, and a subscriber
of the arm's key. The laptop side: three clients on `config/zenoh/laptop-client.json5`
(one subscribing to the frames, one to everything, one to the world's and the arm's keys)
and one putting 100 B at 5 Hz toward the robot. Every process is plain Zenoh; none is
leafbot's.

    python scripts/zenoh_link_probe.py cut --cuts 5            # cut the link 5 s, 5 times
    python scripts/zenoh_link_probe.py rate --rate 20mbit      # tbf on the robot's veth
    ... --router-set 'qos/network=[]'                          # Zenoh's defaults instead

`cut` prints one JSON line per cut: the longest gap in the arm's messages at the robot's own
subscriber and where it began (seconds after the cut), and per laptop subscription the
seconds from the link's return to its first message (null: none within `--wait`). `rate`
prints the messages per second each subscriber got over 15 s. Both print the camera's puts
that waited over 0.5 s.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any

from leafbot.bench.bus import Veth, veth_namespaces

REPO = pathlib.Path(__file__).resolve().parents[1]
# (process, key) pairs whose return after a cut is timed
WATCH = [
    ("perception", "r/frames"),
    ("recorder", "r/frames"),
    ("recorder", "r/state"),
    ("conductor", "r/event"),
    ("conductor", "r/state"),
    ("robot-sub", "l/cmd"),
    ("robot-sub", "r/state"),
]


def _say(lock: threading.Lock, **kw: Any) -> None:
    with lock:
        print(json.dumps({"t": time.monotonic(), **kw}), flush=True)


def role_pub(config: str, specs: list[str]) -> None:
    """Put on each `key:bytes:hz` in its own thread, as a blocking publisher."""
    import zenoh

    session = zenoh.open(zenoh.Config.from_file(config))
    lock = threading.Lock()

    def run(key: str, size: int, hz: float) -> None:
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        payload = bytes(size)
        while True:
            t0 = time.monotonic()
            pub.put(payload)
            took = time.monotonic() - t0
            if took > 0.5:
                _say(lock, slow=key, wait=took)
            time.sleep(max(0.0, 1.0 / hz - took))

    for spec in specs:
        key, size, hz = spec.split(":")
        threading.Thread(target=run, args=(key, int(size), float(hz)), daemon=True).start()
    while True:
        time.sleep(1.0)


def role_sub(config: str, keys: list[str]) -> None:
    """Print one line per sample received on each key."""
    import zenoh

    session = zenoh.open(zenoh.Config.from_file(config))
    lock = threading.Lock()
    subs = [session.declare_subscriber(k, lambda s: _say(lock, key=str(s.key_expr))) for k in keys]
    _say(lock, ready=len(subs))
    while True:
        time.sleep(1.0)


def role_router(config: str, sets: list[str]) -> None:
    import zenoh

    conf = zenoh.Config.from_file(config)
    for item in sets:
        path, value = item.split("=", 1)
        conf.insert_json5(path, value)
    session = zenoh.open(conf)
    while not session.is_closed():
        time.sleep(1.0)


class Probe:
    """The two namespaces and their processes; `lines[name]` holds what each printed."""

    def __init__(self, args: argparse.Namespace, tmp: pathlib.Path, net: Veth) -> None:
        self.net = net
        self.procs: dict[str, subprocess.Popen[str]] = {}
        self.lines: dict[str, list[dict[str, Any]]] = {}
        self.last: dict[tuple[str, str], float] = {}
        self.tmp = tmp
        router = pathlib.Path(args.router_config).read_text()
        assert router.count('"tcp/0.0.0.0:7447"') == 1, "the router config's listen changed"
        router = router.replace(
            '"tcp/0.0.0.0:7447"', f'"tcp/{net.robot_addr}:7447", "tcp/127.0.0.1:7447"'
        )
        (tmp / "router.json5").write_text(router)
        (tmp / "robot-client.json5").write_text(
            '{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:7447"]},'
            " scouting: {multicast: {enabled: false}}}"
        )
        laptop = (REPO / "config" / "zenoh" / "laptop-client.json5").read_text()
        assert laptop.count("link: {") == 1, "the laptop config's layout changed"
        laptop = laptop.replace("robot.local", net.robot_addr).replace(
            "link: {", "shared_memory: { enabled: false },\n    link: {"
        )
        (tmp / "laptop-client.json5").write_text(laptop)
        self.router_sets = args.router_set

    def sh(self, *cmd: str, check: bool = True) -> None:
        subprocess.run(cmd, check=check, capture_output=True, text=True)

    def up(self) -> None:
        """Start the router and the clients (the namespaces are `veth_namespaces`')."""
        robot, laptop = self.net.robot, self.net.laptop
        rc, lc = str(self.tmp / "robot-client.json5"), str(self.tmp / "laptop-client.json5")
        self.start("router", robot, "router", str(self.tmp / "router.json5"), *self.router_sets)
        time.sleep(1.0)
        self.start("camera", robot, "pub", rc, "r/frames:800000:15")
        self.start("arm", robot, "pub", rc, "r/state:200:20")
        self.start("world", robot, "pub", rc, "r/event:100:0.5")
        self.start("operator", laptop, "pub", lc, "l/cmd:100:5")
        self.start("robot-sub", robot, "sub", rc, "r/state", "l/cmd")
        self.start("perception", laptop, "sub", lc, "r/frames")
        self.start("recorder", laptop, "sub", lc, "r/**", "l/**")
        self.start("conductor", laptop, "sub", lc, "r/event", "r/state")
        time.sleep(4.0)

    def start(self, name: str, ns: str, *args: str) -> None:
        cmd = ["ip", "netns", "exec", ns, sys.executable, __file__, "_role", *args]
        err = (self.tmp / f"{name}.err").open("w")
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
        self.procs[name], self.lines[name] = p, []

        def read() -> None:
            assert p.stdout is not None
            for line in p.stdout:
                try:
                    d = json.loads(line)
                except json.JSONDecodeError:
                    continue
                self.lines[name].append(d)
                if "key" in d:
                    self.last[(name, d["key"])] = d["t"]

        threading.Thread(target=read, daemon=True).start()

    def slow_puts(self, t0: float, t1: float) -> list[float]:
        return [
            round(d["wait"], 1) for d in self.lines["camera"] if "slow" in d and t0 <= d["t"] <= t1
        ]

    def cut(self, seconds: float, wait_s: float) -> dict[str, Any]:
        t_cut = time.monotonic()
        self.sh("ip", "-n", self.net.robot, "link", "set", self.net.robot_dev, "down")
        time.sleep(seconds)
        self.sh("ip", "-n", self.net.robot, "link", "set", self.net.robot_dev, "up")
        t_up = time.monotonic()
        back: dict[tuple[str, str], float] = {}
        while time.monotonic() < t_up + wait_s and len(back) < len(WATCH):
            for w in WATCH:
                if w not in back and self.last.get(w, -1e9) > t_up:
                    back[w] = self.last[w] - t_up
            time.sleep(0.05)
        arm = [
            d["t"]
            for d in self.lines["robot-sub"]
            if d.get("key") == "r/state" and t_cut - 1.0 <= d["t"] <= t_up + 5.0
        ]
        gaps = [
            (round(a - t_cut, 1), round(b - a, 2))
            for a, b in itertools.pairwise(arm)
            if b - a > 0.5
        ]
        return {
            "robot_gaps_after_cut_s": gaps,
            "back_after_return_s": {
                f"{n}:{k}": round(back[(n, k)], 2) if (n, k) in back else None for n, k in WATCH
            },
            "camera_slow_puts_s": self.slow_puts(t_cut, t_up + wait_s),
        }

    def rate(self, tbf: str, over_s: float = 15.0) -> dict[str, Any]:
        tbf_args = ["tbf", "rate", tbf, "burst", "256kbit", "latency", "200ms"]
        self.sh(*self.net.robot_prefix, "tc", "qdisc", "add", "dev", self.net.robot_dev, "root",
                *tbf_args)  # fmt: skip
        time.sleep(3.0)
        t0 = time.monotonic()
        time.sleep(over_s)
        t1 = time.monotonic()

        def hz(name: str, key: str) -> float:
            n = sum(1 for d in self.lines[name] if d.get("key") == key and t0 <= d["t"] <= t1)
            return round(n / (t1 - t0), 1)

        return {
            "rate": tbf,
            **{f"{n}:{k}_hz": hz(n, k) for n, k in WATCH},
            "camera_slow_puts_s": self.slow_puts(t0, t1),
        }

    def down(self) -> None:
        for p in self.procs.values():
            p.kill()


def main() -> int:
    if len(sys.argv) > 2 and sys.argv[1] == "_role":
        role, config, *rest = sys.argv[2:]
        {"pub": role_pub, "sub": role_sub, "router": role_router}[role](config, rest)
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("mode", choices=["cut", "rate"])
    ap.add_argument("--cuts", type=int, default=3, help="cut: how many cuts (default 3)")
    ap.add_argument("--seconds", type=float, default=5.0, help="cut: each cut's length (5 s)")
    ap.add_argument("--wait", type=float, default=20.0, help="cut: how long to wait for a return")
    ap.add_argument("--rate", default="20mbit", help="rate: tbf's rate (20mbit)")
    ap.add_argument(
        "--router-config", default=str(REPO / "config" / "zenoh" / "robot-router.json5")
    )
    ap.add_argument(
        "--router-set",
        action="append",
        default=[],
        metavar="PATH=JSON5",
        help="a Zenoh config value for the router, e.g. 'qos/network=[]'",
    )
    args = ap.parse_args()
    if os.geteuid() != 0:
        print("needs root (ip netns)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="lbprobe-") as tmp, veth_namespaces() as net:
        probe = Probe(args, pathlib.Path(tmp), net)
        try:
            probe.up()
            if args.mode == "rate":
                print(json.dumps(probe.rate(args.rate)), flush=True)
            for i in range(args.cuts if args.mode == "cut" else 0):
                print(json.dumps({"cut": i + 1, **probe.cut(args.seconds, args.wait)}), flush=True)
                time.sleep(4.0)
        finally:
            probe.down()
    return 0


if __name__ == "__main__":
    sys.exit(main())
