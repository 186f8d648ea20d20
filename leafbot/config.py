"""Configuration: the shipped TOML defaults, a user file, the environment, then `--set` flags.

The merged result is validated into typed sections when it is loaded, so a typo or a value
out of range stops a service at start-up with the offending key named, not at its first
message. Precedence (last wins): ``config/default.toml``, ``--config FILE``,
``LEAFBOT_<SECTION>__<KEY>=value`` environment variables, ``--set section.key=value``.
"""

from __future__ import annotations

import copy
import os
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec

REPO_ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = Path(os.environ.get("LEAFBOT_CONFIG_DIR", REPO_ROOT / "config"))
DEFAULT_FILE = CONFIG_DIR / "default.toml"
ENV_PREFIX = "LEAFBOT_"

Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class ConfigError(Exception):
    """A configuration file, override or value that cannot be used; the message names it."""


class _Section(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    pass


class ZenohSection(_Section, frozen=True):
    config_file: str = ""
    mode: Literal["peer", "client", "router"] = "client"
    connect: list[str] = []
    listen: list[str] = []
    multicast_scouting: bool = False


class SimSection(_Section, frozen=True):
    time_scale: Annotated[float, msgspec.Meta(gt=0, le=1000)] = 1.0


class WorldSection(_Section, frozen=True):
    seed: Annotated[int, msgspec.Meta(ge=0, lt=2**31)] = 1
    crop: Literal["avocado", "clementine", "lemon", "grapefruit"] = "avocado"
    outdoor: bool = False
    distance_m: Annotated[float, msgspec.Meta(ge=0.15, le=2.0)] = 0.40
    truth_rate_hz: Positive = 2.0


class CameraSection(_Section, frozen=True):
    backend: Literal["synthetic", "realsense"] = "synthetic"
    width: Literal[848, 640] = 848
    rate_hz: Annotated[float, msgspec.Meta(gt=0, le=90)] = 30.0
    mount_position_m: Vec3 = (0.0, 0.07, 0.03)
    mount_orientation: Quat = (0.0, 0.0, 1.0, 0.0)
    # synthetic backend: each frame's noise drawn afresh ("frame", as a real camera's), or
    # from the view ("view": the world's seed, the scene, the leaves cut and the arm's
    # joints), so that one view gives one frame however many are taken of it
    noise_seed: Literal["frame", "view"] = "frame"
    # realsense backend only
    serial: str = ""
    preset: Literal["default", "high_accuracy", "high_density", "medium_density"] = "high_accuracy"
    spatial_filter: bool = False
    temporal_filter: bool = False


class PerceptionSection(_Section, frozen=True):
    method: Literal["paper", "default"] = "default"
    max_points: Annotated[int, msgspec.Meta(gt=0)] = 2_000_000
    # a warning in the log once no depth frame has come for this long (0: never)
    silence_warn_s: Annotated[float, msgspec.Meta(ge=0)] = 3.0
    paper: dict[str, Any] = {}
    # the default method's parameters for the robot's service (and bench capture), over
    # the detector's own defaults (which `leafbot detect` and bench perception use)
    default: dict[str, Any] = {}

    def params(self) -> dict[str, Any]:
        """The parameters of the chosen method's detector."""
        return dict(self.paper if self.method == "paper" else self.default)


class ArmSection(_Section, frozen=True):
    backend: Literal["sim"] = "sim"
    variant: Literal["j2n6s300", "j2s6s300"] = "j2n6s300"
    speed: Literal["maximum", "driver_default"] = "maximum"
    state_rate_hz: Annotated[float, msgspec.Meta(ge=20, le=500)] = 25.0
    cutter_offset_m: Annotated[float, msgspec.Meta(ge=0, le=0.5)] = 0.205
    linear_speed_m_s: Annotated[float, msgspec.Meta(gt=0, le=0.5)] = 0.2
    # Wood the camera cannot see: beyond every detected leaf's stem point, along its midrib
    # away from the blade, this far is treated as an obstacle in the clearance check (0: off)
    twig_prior_m: Annotated[float, msgspec.Meta(ge=0, le=0.1)] = 0.05
    # ... except where the frame sees more than this beyond a prior point: free space, no
    # twig there (0: keep every prior point)
    twig_carve_m: Annotated[float, msgspec.Meta(ge=0, le=0.1)] = 0.01
    # Detected blades are left out of the clearance check's cloud: as perception's blade
    # pixels, grown by blade_margin_px ("pixels"), or as each blade's bounding box ("boxes")
    clearance_blades: Literal["pixels", "boxes"] = "pixels"
    blade_margin_px: Annotated[int, msgspec.Meta(ge=0, le=20)] = 10
    # ... except the margin's pixels nearer than every blade pixel within the margin by more
    # than this plus 3 sigma of the depth noise (a twig in front of a blade's edge); < 0: off
    blade_front_m: Annotated[float, msgspec.Meta(ge=-1, le=0.1)] = -1.0
    # The target leaf's own blade and petiole are left out of its check: its box grown by
    # target_margin_m (and across the blade by target_band_m more) and its petiole's segment
    target_margin_m: Annotated[float, msgspec.Meta(ge=0, le=0.05)] = 0.012
    target_band_m: Annotated[float, msgspec.Meta(ge=0, le=0.05)] = 0.01
    # The chamber, grown by clearance_margin_m on every side, may sweep at most
    # max_cloud_hits points of that cloud (a few stray, flying, pixels are not a branch)
    clearance_margin_m: Annotated[float, msgspec.Meta(ge=0, le=0.05)] = 0.005
    max_cloud_hits: Annotated[int, msgspec.Meta(ge=0, le=50)] = 3
    # The viability check solves IK for at most this many clear approaches (of the 50 about
    # the nominal one) and validates the quickest retrieval first ("quickest") or the one
    # nearest the nominal approach first ("nearest")
    check_approaches: Annotated[int, msgspec.Meta(ge=1, le=50)] = 24
    # ... and for each, the offset pose's IK from this many random seeds besides the cut
    # pose's branch and home (the quickest branch found is tried first; 0: those two only)
    check_ik_seeds: Annotated[int, msgspec.Meta(ge=0, le=64)] = 0
    # The way back after a cut: a line this far back from the cut pose, then the joint move
    # home where the check found it clear of the cloud (0: the paper's way, back along the
    # approach line to the offset pose, then home)
    retreat_back_m: Annotated[float, msgspec.Meta(ge=0.0, le=0.3)] = 0.03
    prefer_approach: Literal["quickest", "nearest"] = "quickest"
    # Only approaches that keep the detected blade this far inside the chamber's sides count
    # (room for perception's error; negative lets it stick out that far, -0.2 turns it off)
    capture_margin_m: Annotated[float, msgspec.Meta(ge=-0.2, le=0.02)] = 0.01
    # ... with the blade turned this far either way about its stem (the midrib's error)
    capture_turn_deg: Annotated[float, msgspec.Meta(ge=0, le=30)] = 0.0
    # A motion the orchestrator commanded while its states were coming stops once none has
    # come for this long (its heartbeat, as the cutter's; 0: off)
    orchestrator_timeout_s: Annotated[float, msgspec.Meta(ge=0, le=10)] = 1.0


class CutterSection(_Section, frozen=True):
    backend: Literal["emulator", "serial"] = "emulator"
    port: str = ""
    status_rate_hz: Annotated[float, msgspec.Meta(ge=10, le=200)] = 20.0
    heartbeat_timeout_s: Annotated[float, msgspec.Meta(gt=0, le=5)] = 0.3
    close_time_s: Positive = 0.25
    orchestrator_timeout_s: Annotated[float, msgspec.Meta(gt=0.2, le=10)] = 1.0
    switch_armed: bool = True


class OrchestratorSection(_Section, frozen=True):
    command_timeout_s: Positive = 30.0
    check_timeout_s: Positive = 10.0
    perception_timeout_s: Positive = 20.0
    max_attempts: Annotated[int, msgspec.Meta(ge=1)] = 20
    # the trial ends once the robot believes this many leaves cut; 0: when no viable leaf
    # is left, as the paper's trials did (its rates are of every viable leaf, all attempted)
    leaves_per_trial: Annotated[int, msgspec.Meta(ge=0)] = 0
    min_leaf_length_m: NonNegative = 0.05
    max_leaf_length_m: Positive = 0.175
    petiole_margin_m: NonNegative = 0.006
    # the offset pose's opening this far beyond the tip; 0: the paper's (a leaf length back)
    offset_beyond_tip_m: NonNegative = 0.015
    # a leaf whose outline runs along nearer surfaces more than this (a fraction) is not
    # viable: it may go on under them (1.0: off)
    max_hidden_outline: Annotated[float, msgspec.Meta(ge=0, le=1)] = 0.002
    # ... but while a trial has no leaf it believes cut and no such leaf is left, a reachable
    # one with at most this much hidden is tried (at most max_hidden_outline: never)
    fallback_hidden_outline: Annotated[float, msgspec.Meta(ge=0, le=1)] = 0.05
    # a leaf whose stem end perception is less sure of (stem_confidence) is not viable
    min_stem_confidence: Annotated[float, msgspec.Meta(ge=0, le=1)] = 0.9
    # a target checked against an earlier view than the latest is checked again before it
    # is tried: an attempt cuts and pushes leaves, and what they hid is seen now
    recheck_stale: bool = False
    verify: bool = True
    resume_after_fault: bool = True
    resume_settle_s: NonNegative = 1.0
    lost_grace_s: NonNegative = 6.0
    link_quiet_s: NonNegative = 1.0
    request_retries: Annotated[int, msgspec.Meta(ge=0)] = 1
    max_resumes: Annotated[int, msgspec.Meta(ge=0)] = 10
    resume_wait_s: NonNegative = 300.0


class RecorderSection(_Section, frozen=True):
    out: str = "runs/session.mcap"
    keys: list[str] = msgspec.field(default_factory=lambda: ["leafbot/**"])
    exclude: list[str] = []
    compression: Literal["zstd", "lz4", "none"] = "lz4"
    chunk_size_bytes: Annotated[int, msgspec.Meta(ge=1024)] = 4 * 1024 * 1024
    split_size_bytes: Annotated[int, msgspec.Meta(ge=0)] = 0  # 0 = one file
    split_duration_s: NonNegative = 0.0  # 0 = one file


class Config(_Section, frozen=True):
    # the robot's id, one level of every key (leafbot/<robot>/...): letters, digits, _ . -
    robot: Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")] = "r1"
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    zenoh: ZenohSection = ZenohSection()
    sim: SimSection = SimSection()
    world: WorldSection = WorldSection()
    camera: CameraSection = CameraSection()
    perception: PerceptionSection = PerceptionSection()
    arm: ArmSection = ArmSection()
    cutter: CutterSection = CutterSection()
    orchestrator: OrchestratorSection = OrchestratorSection()
    recorder: RecorderSection = RecorderSection()

    def to_dict(self) -> dict[str, Any]:
        return msgspec.to_builtins(self)


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as exc:
        raise ConfigError(f"configuration file {path} does not exist") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"configuration file {path} is not valid TOML: {exc}") from exc
    except OSError as exc:  # a directory, no permission
        raise ConfigError(f"configuration file {path} cannot be read: {exc}") from exc


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _parse_value(text: str) -> Any:
    """A TOML value (number, bool, string, array); a bare word is taken as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _set_path(tree: dict[str, Any], dotted: str, value: Any, origin: str) -> None:
    parts = dotted.split(".")
    if not all(parts):
        raise ConfigError(f"{origin}: {dotted!r} is not a dotted key such as perception.method")
    node = tree
    for p in parts[:-1]:
        child = node.setdefault(p, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{origin}: {dotted!r}: {p!r} is a value, not a section")
        node = child
    node[parts[-1]] = value


def parse_overrides(items: list[str], origin: str = "--set") -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(
                f"{origin} {item!r}: expected key=value, e.g. perception.method=paper"
            )
        k, v = item.split("=", 1)
        _set_path(tree, k.strip(), _parse_value(v.strip()), origin)
    return tree


def env_overrides(environ: dict[str, str]) -> dict[str, Any]:
    """``LEAFBOT_ARM__SPEED=driver_default`` -> ``{"arm": {"speed": "driver_default"}}``."""
    tree: dict[str, Any] = {}
    for name, value in environ.items():
        if not name.startswith(ENV_PREFIX) or name == "LEAFBOT_CONFIG_DIR":
            continue
        rest = name[len(ENV_PREFIX) :].lower()
        if "__" not in rest and rest not in ("robot", "log_level"):
            continue
        dotted = name[len(ENV_PREFIX) :].lower().replace("__", ".")
        _set_path(tree, dotted, _parse_value(value), f"environment {name}")
    return tree


def load(
    file: str | Path | None = None,
    overrides: list[str] | None = None,
    environ: dict[str, str] | None = None,
) -> Config:
    """The validated configuration (see the module docstring for the precedence)."""
    tree = _read_toml(DEFAULT_FILE) if DEFAULT_FILE.exists() else {}
    if file:
        tree = _merge(tree, _read_toml(Path(file)))
    tree = _merge(tree, env_overrides(dict(os.environ if environ is None else environ)))
    tree = _merge(tree, parse_overrides(overrides or []))
    try:
        return msgspec.convert(tree, Config)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"invalid configuration: {exc}") from exc


def replace(config: Config, **sections: dict[str, Any]) -> Config:
    """A copy of `config` with some values of some sections changed (validated)."""
    tree = config.to_dict()
    for name, values in sections.items():
        if isinstance(tree.get(name), dict):
            tree[name] = _merge(tree[name], values)
        else:
            tree[name] = values
    try:
        return msgspec.convert(tree, Config)
    except msgspec.ValidationError as exc:
        raise ConfigError(f"invalid configuration: {exc}") from exc
