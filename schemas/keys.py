"""Key expressions: every key leafbot uses, as named constants, and the type each carries.

All keys live under ``leafbot/<robot>/`` so that a fleet shares one Zenoh network. The
constants below are the part after that prefix; `key(robot, suffix)` joins them.
"""

from __future__ import annotations

from . import messages as m

ROOT = "leafbot"
DEFAULT_ROBOT = "r1"

CAMERA_DEPTH = "camera/depth"
PERCEPTION_CANDIDATES = "perception/candidates"
ARM_STATE = "arm/state"
ARM_CMD = "arm/cmd"
CUTTER_STATUS = "cutter/status"
CUTTER_CMD = "cutter/cmd"
ORCHESTRATOR_STATE = "orchestrator/state"
ORCHESTRATOR_EVENTS = "orchestrator/events"
ORCHESTRATOR_TRIAL = "orchestrator/trial"
ORCHESTRATOR_CMD = "orchestrator/cmd"
WORLD_TRUTH = "world/truth"
WORLD_OUTCOME = "world/outcome"
WORLD_RETREAT = "world/retreat"
WORLD_CMD = "world/cmd"
ALIVE = "alive"

#: Published keys and the message type each carries.
PUBLISHED: dict[str, type[m.Message]] = {
    CAMERA_DEPTH: m.DepthFrame,
    PERCEPTION_CANDIDATES: m.LeafCandidates,
    ARM_STATE: m.ArmState,
    CUTTER_STATUS: m.CutterStatus,
    ORCHESTRATOR_STATE: m.OrchestratorState,
    ORCHESTRATOR_EVENTS: m.TrialEvent,
    ORCHESTRATOR_TRIAL: m.TrialSummary,
    WORLD_TRUTH: m.WorldTruth,
    WORLD_OUTCOME: m.CutOutcome,
    WORLD_RETREAT: m.RetreatOutcome,
}

#: Queryable keys: request type -> reply type.
QUERYABLE: dict[str, tuple[type[m.Message], type[m.Message]]] = {
    ARM_CMD: (m.ArmCommand, m.ArmReply),
    CUTTER_CMD: (m.CutterCommand, m.CutterReply),
    ORCHESTRATOR_CMD: (m.OrchestratorCommand, m.OrchestratorReply),
    WORLD_CMD: (m.WorldCommand, m.WorldReply),
}

SERVICES = ("world", "camera", "perception", "arm", "cutter", "orchestrator", "recorder")


def key(robot: str, suffix: str) -> str:
    """The full key expression ``leafbot/<robot>/<suffix>``."""
    if not robot or "/" in robot or "*" in robot:
        raise ValueError(f"robot id {robot!r} must be a non-empty name without '/' or '*'")
    return f"{ROOT}/{robot}/{suffix}"


def alive_key(robot: str, service: str) -> str:
    """The liveliness token key of one service."""
    return key(robot, f"{ALIVE}/{service}")


def suffix_of(full_key: str) -> tuple[str, str]:
    """Split ``leafbot/<robot>/<suffix>`` into (robot, suffix)."""
    parts = full_key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"{full_key!r} is not a leafbot key (leafbot/<robot>/...)")
    return parts[1], parts[2]


def type_for_key(full_key: str) -> type[m.Message] | None:
    """The message type published on a full key, or None if the key is not a known one."""
    try:
        _, suffix = suffix_of(full_key)
    except ValueError:
        return None
    return PUBLISHED.get(suffix)
