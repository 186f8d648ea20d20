"""`leafbot router`: where it listens when given a config file, with and without --listen."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from leafbot.demo import free_port


def _reaches(endpoint: str, timeout_s: float = 10.0) -> bool:
    """Whether a client session connecting to `endpoint` finds a router there."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            session = zenoh.open(conf)
        except Exception:  # not listening yet (a client with no router fails to open)
            time.sleep(0.2)
            continue
        try:
            return len(list(session.info.routers_zid())) > 0
        finally:
            session.close()
    return False


@pytest.fixture
def two_port_config(tmp_path: Path) -> tuple[Path, list[str]]:
    ends = [f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"]
    path = tmp_path / "router.json5"
    listen = ", ".join(f'"{e}"' for e in ends)
    path.write_text(
        f'{{ mode: "router", listen: {{ endpoints: [{listen}] }},'
        " scouting: { multicast: { enabled: false } } }"
    )
    return path, ends


def _router(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "leafbot", "router", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _stop(proc: subprocess.Popen) -> str:
    proc.terminate()
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


def test_without_listen_the_router_keeps_every_endpoint_of_its_config_file(
    two_port_config: tuple[Path, list[str]],
) -> None:
    # (robot-router-secure.json5 lists TLS for the laptop and TCP on loopback for the
    # robot's own services: a --listen that replaced the list cut the robot off)
    path, ends = two_port_config
    proc = _router("--zenoh-config", str(path))
    try:
        assert all(_reaches(e) for e in ends)
    finally:
        out = _stop(proc)
    assert f"listening on {ends[0]}, {ends[1]}" in out


def test_repeated_listen_options_replace_the_files_endpoints(
    two_port_config: tuple[Path, list[str]],
) -> None:
    path, ends = two_port_config
    other = f"tcp/127.0.0.1:{free_port()}"
    proc = _router("--zenoh-config", str(path), "--listen", other, "--listen", ends[1])
    try:
        assert _reaches(other) and _reaches(ends[1])
        assert not _reaches(ends[0], timeout_s=1.0)
    finally:
        out = _stop(proc)
    assert f"listening on {other}, {ends[1]}" in out
