"""The deployment files: compose (by a real validator), the Dockerfile's stages, the Zenoh
configs, and the secured router (user/password, access control, mutual TLS) on loopback."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from leafbot.demo import free_port

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker-compose.yml"
DOCKERFILE = REPO / "Dockerfile"
ZENOH_DIR = REPO / "config" / "zenoh"
SECURE_ROUTER = ZENOH_DIR / "robot-router-secure.json5"
DEPLOY_DOC = REPO / "docs" / "deploy.md"
PROFILES = ("robot", "laptop", "sim")
ROLES = ("world", "camera", "perception", "arm", "cutter", "orchestrator", "recorder")
# what each profile runs (the split; the sim's camera and cutter are stand-ins)
EXPECTED_PROFILES = {
    "router": {"robot", "sim"},
    "camera": {"robot"},
    "arm": {"robot", "sim"},
    "cutter": {"robot"},
    "perception": {"laptop", "sim"},
    "orchestrator": {"laptop", "sim"},
    "recorder": {"laptop", "sim"},
    "world": {"sim"},
    "sim-camera": {"sim"},
    "sim-cutter": {"sim"},
}
COMPOSE_ENV = {"LEAFBOT_ROBOT_HOST": "192.0.2.1"}  # documentation address, never contacted


# --- compose ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def compose_bin() -> str:
    """Debian's `docker-compose` (installed here with apt-get when missing and root)."""
    found = shutil.which("docker-compose")
    if found:
        return found
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        pytest.skip("docker-compose is not installed (run as root to install it with apt-get)")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    done = subprocess.run(
        ["apt-get", "install", "-y", "-qq", "docker-compose"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    if done.returncode != 0:
        subprocess.run(["apt-get", "update", "-qq"], capture_output=True, env=env, timeout=600)
        done = subprocess.run(
            ["apt-get", "install", "-y", "-qq", "docker-compose"],
            capture_output=True,
            text=True,
            env=env,
            timeout=600,
        )
    found = shutil.which("docker-compose")
    if not found:
        pytest.skip(f"could not install docker-compose with apt-get: {done.stderr[-500:]}")
    return found


def compose_config(compose_bin: str, *args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, **COMPOSE_ENV)
    return subprocess.run(
        [compose_bin, "--project-directory", str(REPO), *args, "config", "-q"],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=60,
    )


@pytest.mark.parametrize("profile", PROFILES)
def test_compose_profile_is_valid(compose_bin: str, profile: str) -> None:
    done = compose_config(compose_bin, "-f", str(COMPOSE), "--profile", profile)
    assert done.returncode == 0, done.stderr


def secure_override() -> str:
    """The `docker-compose.secure.yml` that docs/deploy.md tells users to write."""
    blocks = re.findall(r"```yaml\n(.*?)```", DEPLOY_DOC.read_text(), flags=re.S)
    found = [b for b in blocks if b.startswith("# docker-compose.secure.yml")]
    assert len(found) == 1, "docs/deploy.md has one ```yaml block for docker-compose.secure.yml"
    return found[0]


@pytest.mark.parametrize("profile", PROFILES)
def test_documented_secure_override_is_valid(
    compose_bin: str, profile: str, tmp_path: Path
) -> None:
    override = tmp_path / "docker-compose.secure.yml"
    override.write_text(secure_override())
    args = ("-f", str(COMPOSE), "-f", str(override), "--profile", profile)
    done = compose_config(compose_bin, *args)
    assert done.returncode == 0, done.stderr


def load_compose(compose_bin: str) -> dict:
    """The compose file as the validator resolves it (anchors merged, variables filled in).

    Compose v2 prints JSON itself; Debian's docker-compose 1.x is Python with PyYAML, so its
    own interpreter turns its YAML output into JSON.
    """
    env = dict(os.environ, **COMPOSE_ENV)
    base = [compose_bin, "--project-directory", str(REPO), "-f", str(COMPOSE)]
    for p in PROFILES:
        base += ["--profile", p]
    run = {"capture_output": True, "text": True, "env": env, "cwd": REPO, "timeout": 60}
    as_json = subprocess.run([*base, "config", "--format", "json"], **run)
    if as_json.returncode == 0 and as_json.stdout.lstrip().startswith("{"):
        return json.loads(as_json.stdout)
    as_yaml = subprocess.run([*base, "config"], **run)
    assert as_yaml.returncode == 0, as_yaml.stderr
    shebang = Path(compose_bin).read_bytes()[:200].split(b"\n")[0].decode(errors="replace")
    if not shebang.startswith("#!") or "python" not in shebang:
        pytest.skip(f"cannot read {compose_bin}'s output as data")
    to_json = "import json, sys, yaml; print(json.dumps(yaml.safe_load(sys.stdin)))"
    done = subprocess.run(
        [*shebang[2:].split(), "-c", to_json],
        input=as_yaml.stdout,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_compose_services_profiles_health_and_restart(compose_bin: str) -> None:
    services = load_compose(compose_bin)["services"]
    assert {n: set(s["profiles"]) for n, s in services.items()} == EXPECTED_PROFILES
    router = services["router"]
    assert router["image"].startswith("eclipse/zenoh:")
    config_arg = router["command"][router["command"].index("-c") + 1]
    assert (ZENOH_DIR / Path(config_arg).name).is_file(), config_arg
    assert any(v.endswith(":/etc/leafbot/zenoh:ro") for v in router["volumes"])
    for name, svc in services.items():
        assert svc["restart"] in ("unless-stopped", "always"), name
        assert svc.get("healthcheck", {}).get("test"), f"{name} has no health check"
        if name == "router":
            continue
        role = name.removeprefix("sim-")
        # the container runs `leafbot <role>` and its health check asks for that role's token
        assert svc["command"][0] == role, name
        test = svc["healthcheck"]["test"]
        assert test[:4] == ["CMD", "python", "-m", "leafbot.healthcheck"], name
        assert test[4] == role, name
        assert svc["build"]["target"] == role, name
        assert svc["image"].startswith(f"leafbot/{role}:"), name
    assert any(d.endswith(":/dev/leafbot-cutter") for d in services["cutter"]["devices"])
    assert "--port" in services["cutter"]["command"]
    assert "/dev/leafbot-cutter" in services["cutter"]["command"]
    out = services["recorder"]["command"][services["recorder"]["command"].index("--out") + 1]
    assert any(out.startswith(v.split(":")[1]) for v in services["recorder"]["volumes"])
    # the laptop's services run on the laptop's client config (a 3 s lease, reconnection
    # for ever), which the image holds under /etc/leafbot/config (Dockerfile: COPY config)
    for name in ("perception", "orchestrator", "recorder"):
        env = services[name]["environment"]
        assert env["LEAFBOT_ROBOT"] == "r1" and env["LEAFBOT_ZENOH__MODE"] == "client", name
        path = Path(env["LEAFBOT_ZENOH__CONFIG_FILE"])
        assert path.parent == Path("/etc/leafbot/config/zenoh"), name
        laptop = zenoh.Config.from_file(str(ZENOH_DIR / path.name))
        assert json.loads(laptop.get_json("transport/link/tx/lease")) == 3000, name
        assert json.loads(laptop.get_json("connect/timeout_ms")) == -1, name
    assert "COPY config /etc/leafbot/config" in DOCKERFILE.read_text()


# --- Dockerfile --------------------------------------------------------------------------------


def dockerfile_stages() -> dict[str, list[str]]:
    """Stage name -> its lines (`FROM ... AS name` starts a stage)."""
    stages: dict[str, list[str]] = {}
    current: list[str] = []
    for line in DOCKERFILE.read_text().splitlines():
        m = re.match(r"FROM\s+\S+\s+AS\s+(\S+)", line, flags=re.I)
        if m:
            current = stages.setdefault(m.group(1), [line])
        elif current:
            current.append(line)
    return stages


def stage_base(stages: dict[str, list[str]], name: str) -> str | None:
    base = stages[name][0].split()[1]
    return base if base in stages else None


def stage_extras(stages: dict[str, list[str]], name: str) -> set[str]:
    text = "\n".join(stages[name])
    args = dict(re.findall(r"^ARG\s+(\w+)=(\S+)", text, flags=re.M))
    found: set[str] = set()
    for extras in re.findall(r"leafbot-\*\.whl\)\[([^\]]+)\]", text):
        extras = re.sub(r"\$\{(\w+)\}", lambda m: args[m.group(1)], extras)
        found.update(e.strip() for e in extras.split(","))
    return found


def requirements_of(extras: set[str]) -> set[str]:
    """The distribution names leafbot[extras] installs (self-references expanded)."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    optional = project["optional-dependencies"]
    names = {_dist_name(r) for r in project["dependencies"]}
    todo, seen = list(extras), set()
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        seen.add(extra)
        for req in optional[extra]:
            nested = re.match(r"leafbot\[([^\]]+)\]", req)
            if nested:
                todo.extend(nested.group(1).split(","))
            else:
                names.add(_dist_name(req))
    return names


def _dist_name(requirement: str) -> str:
    return re.split(r"[<>=!~;\[ ]", requirement, maxsplit=1)[0].lower()


def test_dockerfile_has_one_stage_per_role_with_only_its_extras(compose_bin: str) -> None:
    stages = dockerfile_stages()
    services = load_compose(compose_bin)["services"]
    targets = {s["build"]["target"] for s in services.values() if "build" in s}
    assert targets <= set(stages), f"compose targets without a stage: {targets - set(stages)}"
    expected = {
        "world": {"sim"},
        "camera": {"realsense", "sim"},
        "perception": {"perception"},
        "arm": {"arm"},
        "cutter": {"cutter"},
        "orchestrator": {"orchestrator"},
        "recorder": {"record"},
    }
    for role in ROLES:
        assert role in stages, f"no Dockerfile stage {role}"
        assert stage_extras(stages, role) == expected[role], role
        # the stage installs nothing but its own extras: its base stages install no wheel
        base = stage_base(stages, role)
        while base is not None:
            assert not stage_extras(stages, base), f"{role} inherits extras from {base}"
            base = stage_base(stages, base)
    cutter = requirements_of(stage_extras(stages, "cutter"))
    assert "pyserial" in cutter
    assert not {"open3d", "open3d-cpu", "scipy", "pin"} & cutter
    assert "open3d" in requirements_of(stage_extras(stages, "perception"))
    # an image without Open3D does not carry Open3D's system libraries either
    for role in ("arm", "cutter", "orchestrator", "recorder"):
        assert stage_base(stages, role) == "runtime", role


# --- Zenoh configs ------------------------------------------------------------------------------


@pytest.mark.parametrize("path", sorted(ZENOH_DIR.glob("*.json5")), ids=lambda p: p.name)
def test_zenoh_config_loads(path: Path) -> None:
    conf = zenoh.Config.from_file(str(path))
    mode = json.loads(conf.get_json("mode"))
    assert mode in ("router", "client", "peer")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_robot_router_listens_on_tcp_7447_and_the_laptop_connects_to_it() -> None:
    router = zenoh.Config.from_file(str(ZENOH_DIR / "robot-router.json5"))
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    laptop = zenoh.Config.from_file(str(ZENOH_DIR / "laptop-client.json5"))
    assert [e.split(":")[-1] for e in json.loads(laptop.get_json("connect/endpoints"))] == ["7447"]
    secure = zenoh.Config.from_file(str(SECURE_ROUTER))
    assert json.loads(secure.get_json("access_control/enabled")) is True
    assert json.loads(secure.get_json("access_control/default_permission")) == "deny"


@pytest.mark.parametrize("name", ["robot-router.json5", "robot-router-secure.json5"])
def test_robot_routers_drop_what_a_dead_link_cannot_take(name: str) -> None:
    """Without these rules a dead laptop link stalled the robot's own traffic for up to 5 s
    and the laptop's sessions now and then lost a key after reconnecting (docs/deploy.md,
    "A dying link")."""
    conf = zenoh.Config.from_file(str(ZENOH_DIR / name))
    rules = json.loads(conf.get_json("qos/network"))
    by_id = {r["id"]: r for r in rules}
    large, every, lo = by_id["large-last"], by_id["never-wait-on-a-link"], by_id["loopback-blocks"]
    # the last matching rule wins: loopback's blocking must come after the catch-all's drop
    assert [r["id"] for r in rules] == ["large-last", "never-wait-on-a-link", "loopback-blocks"]
    for rule in (large, every, lo):
        assert rule["flows"] == ["egress"] and rule["messages"] == ["put"]
    for rule in (large, every):
        assert rule["overwrite"]["congestion_control"] == "drop"
        assert not rule.get("interfaces") and not rule.get("link_protocols")  # every link
    assert lo["interfaces"] == ["lo"] and lo["overwrite"]["congestion_control"] == "block"
    # a frame's fragments may wait 200 ms for room (Zenoh's default starved a 20 Mbit/s link)
    drop = json.loads(conf.get_json("transport/link/tx/queue/congestion_control/drop"))
    assert drop["max_wait_before_drop_fragments"] == 200_000
    # (Zenoh gives the open range back as "65536..0"; the file says "65536..")
    assert large["payload_size"].startswith("65536..")
    assert large["overwrite"]["priority"] == "data_low"


def test_the_robot_router_sends_large_puts_at_the_lowest_data_priority() -> None:
    """The rules act: through a router on robot-router.json5, a frame-sized put arrives at
    DATA_LOW and a small one at the publisher's DATA."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config.from_file(str(ZENOH_DIR / "robot-router.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    got: list[tuple[int, zenoh.Priority]] = []
    with zenoh.open(conf):
        client = zenoh.Config()
        client.insert_json5("mode", '"client"')
        client.insert_json5("connect/endpoints", json.dumps([endpoint]))
        client.insert_json5("scouting/multicast/enabled", "false")
        client.insert_json5("transport/shared_memory/enabled", "false")
        with zenoh.open(client) as pub, zenoh.open(client) as sub:
            sub.declare_subscriber(
                "leafbot/r1/x", lambda s: got.append((len(s.payload.to_bytes()), s.priority))
            )
            # (the route through the router first: a 1-byte put until one arrives)
            deadline = time.monotonic() + 10.0
            while not got and time.monotonic() < deadline:
                pub.put("leafbot/r1/x", bytes(1))
                time.sleep(0.05)
            for size in (100, 800_000):
                pub.put("leafbot/r1/x", bytes(size))
            deadline = time.monotonic() + 5.0
            while len([g for g in got if g[0] > 1]) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
    assert got, "nothing came through the router"
    assert sorted(g for g in got if g[0] > 1) == [
        (100, zenoh.Priority.DATA),
        (800_000, zenoh.Priority.DATA_LOW),
    ]


# --- the secured router on loopback ---------------------------------------------------------


@pytest.fixture(scope="module")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """What scripts/make-certs.sh makes: CA, certificates, users.txt, per-user client configs."""
    if not shutil.which("openssl"):
        pytest.skip("openssl is not installed")
    out = tmp_path_factory.mktemp("secrets")
    done = subprocess.run(
        ["bash", str(REPO / "scripts" / "make-certs.sh"), "-o", str(out), "-n", "localhost"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return out


def open_with(path: Path, secrets: Path, **json5: object) -> zenoh.Session:
    text = path.read_text().replace("/etc/leafbot/secrets", str(secrets))
    tmp = secrets / f"open-{path.name}"
    tmp.write_text(text)
    conf = zenoh.Config.from_file(str(tmp))
    for key, value in json5.items():
        conf.insert_json5(key.replace("__", "/"), json.dumps(value))
    return zenoh.open(conf)


@dataclass
class SecureRouter:
    secrets: Path
    tcp: str
    tls: str

    def client(self, user: str, endpoint: str | None = None, **json5: object) -> zenoh.Session:
        extra: dict[str, object] = {"connect__endpoints": [endpoint or self.tcp]}
        extra.update(json5)
        return open_with(self.secrets / "zenoh" / f"{user}.json5", self.secrets, **extra)


@pytest.fixture(scope="module")
def secure_router(secrets: Path) -> Iterator[SecureRouter]:
    tcp = f"tcp/127.0.0.1:{free_port()}"
    tls = f"tls/localhost:{free_port()}"
    router = open_with(
        SECURE_ROUTER, secrets, listen__endpoints=[tls.replace("localhost", "127.0.0.1"), tcp]
    )
    try:
        yield SecureRouter(secrets, tcp, tls)
    finally:
        router.close()


def answer(session: zenoh.Session, key: str, calls: list[str]) -> zenoh.Queryable:
    def on_query(query: zenoh.Query) -> None:
        calls.append(key)
        query.reply(key, b"accepted")

    return session.declare_queryable(key, on_query)


def replies(session: zenoh.Session, key: str, timeout_s: float = 1.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=timeout_s) if r.ok]


def wait_until(predicate: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def test_only_the_orchestrator_may_command_the_arm_and_the_cutter(
    secure_router: SecureRouter,
) -> None:
    arm = secure_router.client("arm")
    cutter = secure_router.client("cutter")
    calls: list[str] = []
    entities = [
        answer(arm, "leafbot/r1/arm/cmd", calls),
        answer(cutter, "leafbot/r1/cutter/cmd", calls),
        arm.liveliness().declare_token("leafbot/r1/alive/arm"),
    ]
    orchestrator = secure_router.client("orchestrator")
    rogue = secure_router.client("perception")  # authenticated, but not the orchestrator
    got: dict[str, list[bytes]] = {"orchestrator": [], "rogue": []}
    lock = threading.Lock()

    def keep(who: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                got[who].append(sample.payload.to_bytes())

        return on_sample

    subs = [
        orchestrator.declare_subscriber("leafbot/r1/*/state", keep("orchestrator")),
        rogue.declare_subscriber("leafbot/r1/*/state", keep("rogue")),
        rogue.declare_subscriber("leafbot/r1/cutter/status", keep("rogue")),
    ]
    try:
        # the orchestrator's identity is answered (retry while the routes settle)
        assert wait_until(lambda: replies(orchestrator, "leafbot/r1/arm/cmd") == [b"accepted"])
        assert replies(orchestrator, "leafbot/r1/cutter/cmd") == [b"accepted"]
        answered = len(calls)
        # the rogue session's queries never reach the arm or the cutter
        for key in ("leafbot/r1/arm/cmd", "leafbot/r1/cutter/cmd", "leafbot/r1/*/cmd"):
            assert replies(rogue, key, timeout_s=0.5) == [], key
        assert len(calls) == answered
        # everyone may read state
        for _ in range(20):
            arm.put("leafbot/r1/arm/state", b"arm-state")
            cutter.put("leafbot/r1/cutter/status", b"cutter-status")
            if wait_until(lambda: len(set(got["rogue"])) == 2, 0.1):
                break
        assert set(got["rogue"]) == {b"arm-state", b"cutter-status"}
        assert b"arm-state" in got["orchestrator"]
        # liveliness (what the health checks and the watchdogs use) works for every user
        tokens = [str(r.ok.key_expr) for r in rogue.liveliness().get("leafbot/r1/alive/*") if r.ok]
        assert tokens == ["leafbot/r1/alive/arm"]
    finally:
        for e in reversed(entities + subs):
            e.undeclare()
        for s in (rogue, orchestrator, cutter, arm):
            s.close()


def test_unknown_users_and_wrong_passwords_are_refused(secure_router: SecureRouter) -> None:
    fail_fast = {"connect__timeout_ms": 1000, "connect__exit_on_failure": True}
    with pytest.raises(zenoh.ZError):
        secure_router.client("orchestrator", transport__auth__usrpwd__password="guess", **fail_fast)
    with pytest.raises(zenoh.ZError):
        secure_router.client("orchestrator", transport__auth__usrpwd__user="rogue", **fail_fast)
    with pytest.raises(zenoh.ZError):  # no credentials at all
        secure_router.client(
            "orchestrator",
            transport__auth__usrpwd__user=None,
            transport__auth__usrpwd__password=None,
            **fail_fast,
        )


def test_laptop_connects_with_mutual_tls_and_a_client_without_certificate_is_refused(
    secure_router: SecureRouter,
) -> None:
    arm = secure_router.client("arm")
    calls: list[str] = []
    q = answer(arm, "leafbot/r1/arm/cmd", calls)
    try:
        with secure_router.client("orchestrator", secure_router.tls) as orchestrator:
            assert wait_until(lambda: replies(orchestrator, "leafbot/r1/arm/cmd") == [b"accepted"])
        with pytest.raises(zenoh.ZError):
            secure_router.client(
                "orchestrator",
                secure_router.tls,
                transport__link__tls__connect_certificate=None,
                transport__link__tls__connect_private_key=None,
                connect__timeout_ms=1500,
            )
    finally:
        q.undeclare()
        arm.close()


def test_healthcheck_sees_a_service_token_and_not_a_missing_one(
    secure_router: SecureRouter,
) -> None:
    arm = secure_router.client("arm")
    token = arm.liveliness().declare_token("leafbot/r1/alive/arm")
    conf = secure_router.secrets / "healthcheck-orchestrator.json5"
    conf.write_text(
        (secure_router.secrets / "zenoh" / "orchestrator.json5")
        .read_text()
        .replace("/etc/leafbot/secrets", str(secure_router.secrets))
    )
    opts = ["--zenoh-config", str(conf), "--connect", secure_router.tcp]
    env = {k: v for k, v in os.environ.items() if not k.startswith("LEAFBOT_")}
    nowhere = ["--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout-s", "0.5"]

    def check(*args: str, environ: dict[str, str] = env) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "leafbot.healthcheck", *args],
                              capture_output=True, text=True, timeout=30, env=environ)  # fmt: skip

    try:
        alive = check("arm", *opts)
        assert alive.returncode == 0, alive.stderr
        missing = check("cutter", *opts, "--timeout-s", "0.5")
        assert missing.returncode == 1, missing.stderr
        no_router = check("arm", *nowhere)
        assert no_router.returncode == 2, no_router.stderr
        # ... also on the laptop's client config, which reconnects for ever (compose sets
        # it for the laptop's services): the check gives up within its time
        laptop = dict(env, LEAFBOT_ZENOH__CONFIG_FILE=str(ZENOH_DIR / "laptop-client.json5"))
        no_robot = check("arm", *nowhere, environ=laptop)
        assert no_robot.returncode == 2 and "cannot open a zenoh session" in no_robot.stderr
    finally:
        token.undeclare()
        arm.close()
