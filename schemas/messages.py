"""Every message on the bus, as frozen typed structs.

Each message is a msgspec `Struct` tagged with its class name in the field `type`, carries
a `Header` and a `schema_version`, and encodes to a MessagePack map that a plain `msgpack`
decoder reads (arrays travel as `NDArray`: raw little-endian bytes plus dtype and shape).
Units are SI; where a name could be ambiguous it carries its unit.
"""

from __future__ import annotations

from typing import ClassVar, Literal

import msgspec

from .types import Header, Intrinsics, NDArray, Pose

Scalar = str | int | float | bool | None


class Message(msgspec.Struct, frozen=True, kw_only=True, tag_field="type", tag=True):
    """Base of every bus message. `SCHEMA_VERSION` is what this code writes and reads."""

    SCHEMA_VERSION: ClassVar[int] = 1
    header: Header
    schema_version: int = 1


# --- camera -----------------------------------------------------------------------------


class DepthFrame(Message, frozen=True, kw_only=True):
    """One depth image. `depth` is uint16 (H, W) in units of `depth_scale_m`; 0 = invalid."""

    depth: NDArray
    depth_scale_m: float = 0.001
    intrinsics: Intrinsics
    camera_pose: Pose  # the camera frame in the arm's base frame when the frame was taken
    robot_time_s: float = 0.0  # simulated robot clock (0 on real hardware)
    scene: str = ""  # simulation: the world scene the frame shows ("" on real hardware)


# --- perception -------------------------------------------------------------------------


class LeafCandidate(msgspec.Struct, frozen=True, kw_only=True):
    """One detected leaf: x axis = midrib (stem to tip), z = blade normal facing the camera."""

    candidate_id: int
    pose_camera: Pose
    pose_base: Pose
    size_m: tuple[float, float, float]  # length, width, thickness
    stem_camera: tuple[float, float, float] | None = None
    stem_base: tuple[float, float, float] | None = None
    points: int
    score: float
    # the chance that the x axis points the right way (stem to tip): 1.0 where unknown
    stem_confidence: float = 1.0
    # the fraction of the blade's outline that runs along a nearer surface (the blade may go
    # on under it: what was seen may be part of the leaf); None where not measured
    hidden_outline: float | None = None


class LeafCandidates(Message, frozen=True, kw_only=True):
    """Perception's answer to one depth frame."""

    frame_seq: int
    frame_stamp_ns: int
    camera_pose: Pose
    method: str
    candidates: list[LeafCandidate]
    timing_ms: dict[str, float]
    dropped_frames: int = 0
    error: str = ""
    # The depth frame's pixels that some candidate's blade is made of, as
    # `np.packbits(mask, axis=1)` of the frame's height x width mask (None when the detector
    # does not trace pixels). The arm's clearance check leaves out exactly these points
    # (leaves are soft) and keeps the branches a blade's bounding box would have hidden.
    blade_mask_bits: NDArray | None = None


# --- arm --------------------------------------------------------------------------------

ArmCommandKind = Literal["home", "move_joints", "move_pose", "move_linear", "stop", "check"]
CommandPhase = Literal["idle", "executing", "succeeded", "failed", "aborted"]


class ArmState(Message, frozen=True, kw_only=True):
    joints_rad: list[float]
    tool_pose: Pose  # the cutter frame (centre of the chamber opening) in the base frame
    moving: bool
    command_id: str = ""
    phase: CommandPhase = "idle"
    faulted: bool = False
    fault_reason: str = ""
    robot_time_s: float = 0.0
    speed_preset: str = ""


class ArmCommand(Message, frozen=True, kw_only=True):
    """A motion or a check. `pose` targets the frame `frame` (default the cutter).
    `command_id`: new for every command; a motion sent again with the id and kind of one
    of the last 32 started (its reply was lost) is answered as that one was, and nothing
    starts twice."""

    command_id: str
    kind: ArmCommandKind
    joints_rad: list[float] | None = None
    pose: Pose | None = None
    frame: str = "cutter"
    # For `check`: the approach and cut poses of a retrieval, checked without moving, and
    # the target leaf (its blade pose, size and stem point), which the clearance check
    # leaves out of the point cloud it checks the chamber against.
    offset_pose: Pose | None = None
    leaf_pose: Pose | None = None
    leaf_size_m: tuple[float, float, float] | None = None
    stem_m: tuple[float, float, float] | None = None


class ArmReply(Message, frozen=True, kw_only=True):
    command_id: str
    accepted: bool
    reason: str = ""
    planned_duration_s: float = 0.0
    viable: bool | None = None
    detail: dict[str, Scalar] = {}
    # For `check`: the approach the arm chose (it searches around the one asked for).
    cut_pose: Pose | None = None
    offset_pose: Pose | None = None
    # ... and the joints it validated at that offset pose (the move there included): a
    # `move_joints` to them from where the check was made is the checked move
    offset_joints_rad: list[float] | None = None
    # ... and, where the way back may be short, the pose a line back from the cut pose
    # reaches, from which the joint move home is clear (else back to the offset pose)
    retreat_pose: Pose | None = None


# --- cutter -----------------------------------------------------------------------------

CutterStateName = Literal["SAFE", "ARMED", "CUTTING", "FAULT", "DISCONNECTED"]


class CutterStatus(Message, frozen=True, kw_only=True):
    state: CutterStateName
    armed: bool
    switch_armed: bool
    estop: bool = False
    gate_pulse_us: int
    gates_closed: bool
    cut_count: int
    fault: str = ""
    firmware_version: str = ""
    link_ok: bool = True
    command_id: str = ""


class CutterCommand(Message, frozen=True, kw_only=True):
    """`command_id`: new for every command; a cut sent again with the id of one of the last
    32 cuts (its reply was lost) is answered as that one was, and not done twice; the
    other kinds are idempotent, and a repeat is done again."""

    command_id: str
    kind: Literal["arm", "disarm", "open", "cut", "clear_fault"]


class CutterReply(Message, frozen=True, kw_only=True):
    command_id: str
    accepted: bool
    reason: str = ""


# --- orchestrator -----------------------------------------------------------------------


class OrchestratorState(Message, frozen=True, kw_only=True):
    state: str
    trial: int
    attempt: int
    target_id: int | None = None
    # where the robot believes its target is (the cut pose's stem point, base frame), so that
    # a judge (the simulated world, or a person replaying the file) knows which leaf it meant
    target_stem_m: tuple[float, float, float] | None = None
    queue_length: int = 0
    reason: str = ""
    busy: bool = False


class TrialEvent(Message, frozen=True, kw_only=True):
    """One transition of the retrieval state machine, with why it happened."""

    trial: int
    attempt: int
    event: str
    from_state: str
    to_state: str
    reason: str = ""
    data: dict[str, Scalar] = {}


class AttemptRecord(msgspec.Struct, frozen=True, kw_only=True):
    """One retrieval attempt as the robot saw it (no ground truth here)."""

    attempt: int
    candidate_id: int
    viable: bool
    reason: str = ""
    believed_cut: bool = False
    perception_s: float = 0.0
    actuation_s: float = 0.0
    overall_s: float = 0.0
    start_ns: int = 0
    end_ns: int = 0
    # the actuation by phase (robot s): offset (to the offset pose), approach (on to the
    # leaf), cut (the gates closing), retreat (back along the approach, then home)
    phases_s: dict[str, float] = {}
    # cut short by a fault, a pause or an e-stop (`reason` says which): its times are only
    # what was spent before, so it is left out of the time statistics and the attempt
    # count; after a resume the leaf may be tried again as an attempt of its own
    interrupted: bool = False
    # it got to CUT (the cut may have happened): every attempt that was not interrupted
    # before it. An interrupted one that did not is no try at the leaf
    reached_cut: bool = True


class TrialSummary(Message, frozen=True, kw_only=True):
    """One trial's numbers as the robot counts them (potential, candidate, viable, ...)."""

    trial: int
    counts: dict[str, int]
    attempts: list[AttemptRecord]
    perception_s: float
    ended_because: str = ""
    # why the first view's checked leaves are not viable: reason kind -> count
    not_viable: dict[str, int] = {}
    # the paper's table V for this trial, as the robot measured it: "perception",
    # "actuation", "overall" -> {"min", "max", "mean", "median", "std", "n"} (s; None
    # where no attempt was made) over its attempts that were not interrupted
    times_s: dict[str, dict[str, float | None]] = {}


class OrchestratorCommand(Message, frozen=True, kw_only=True):
    command_id: str
    kind: Literal["start", "pause", "resume", "estop", "reset"]
    trial: int = 0


class OrchestratorReply(Message, frozen=True, kw_only=True):
    command_id: str
    accepted: bool
    reason: str = ""


# --- world (simulation only: ground truth, never read by the orchestrator) ---------------


class LeafTruth(msgspec.Struct, frozen=True, kw_only=True):
    leaf_id: int
    centre_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    axis: tuple[float, float, float]
    length_m: float
    width_m: float
    petiole_base_m: tuple[float, float, float]
    blade_start_m: tuple[float, float, float]
    visible_fraction: float = 0.0


class WorldTruth(Message, frozen=True, kw_only=True):
    scene_seed: int
    crop: str
    leaves: list[LeafTruth]
    removed_ids: list[int]


class CutOutcome(Message, frozen=True, kw_only=True):
    """The world's judgement of one cut: what was inside, and where the blade crossed."""

    scene_seed: int
    cut_index: int
    target_id: int | None
    category: Literal["clean", "near_miss", "middle", "miss"]
    captured_ids: list[int]
    severed_ids: list[int]
    collateral_ids: list[int]
    collision: bool
    cut_distance_from_stem_m: float | None = None
    cutter_pose: Pose


class RetreatOutcome(Message, frozen=True, kw_only=True):
    """The world's judgement of the way back after cut `cut_index`: the chamber swept from
    the cut pose until the arm was at rest at home again. Branches the cut's own approach
    touched are that incident, not listed again here."""

    scene_seed: int
    cut_index: int
    collision: bool
    collision_branch_ids: list[int]


class WorldCommand(Message, frozen=True, kw_only=True):
    command_id: str
    kind: Literal["reset"]
    scene_seed: int


class WorldReply(Message, frozen=True, kw_only=True):
    command_id: str
    accepted: bool
    reason: str = ""


ALL_MESSAGES: tuple[type[Message], ...] = (
    DepthFrame,
    LeafCandidates,
    ArmState,
    ArmCommand,
    ArmReply,
    CutterStatus,
    CutterCommand,
    CutterReply,
    OrchestratorState,
    TrialEvent,
    TrialSummary,
    OrchestratorCommand,
    OrchestratorReply,
    WorldTruth,
    CutOutcome,
    RetreatOutcome,
    WorldCommand,
    WorldReply,
)
