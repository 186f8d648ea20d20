"""The arm service: `arm/cmd` (home, move_joints, move_pose, move_linear, stop, check) and
`arm/state` at `arm.state_rate_hz`.

The backend here is the kinematic simulation (`sim.py`) on the Kinova model of
`kinematics.py`; a hardware backend (kinova-ros actions, or Kinova's SDK) implements the same
four calls: `joints()`, `execute(trajectory, command_id)`, `stop()`, `snapshot()`.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from leafbot.runtime import RateLoop, ServiceContext
from leafbot.schemas import ArmCommand, ArmReply, ArmState, Pose, keys

from .errors import ArmError, PlanningError
from .kinematics import ArmModel
from .motion import DRIVER_DEFAULT, MAXIMUM, SpeedLimits, plan_joint_move, plan_linear_move
from .sim import SimArm

log = logging.getLogger("leafbot.arm")

SPEEDS = {"maximum": MAXIMUM, "driver_default": DRIVER_DEFAULT}


class Planner:
    """Turns commands into trajectories and answers viability checks (no I/O)."""

    def __init__(self, model: ArmModel, limits: SpeedLimits, linear_speed_m_s: float) -> None:
        self.model = model
        self.limits = limits
        self.linear_speed_m_s = min(linear_speed_m_s, limits.cartesian_v_max_m_s)
        self.approach_variants = approach_variants()

    def joint_move(self, q: np.ndarray, goal: np.ndarray):
        return plan_joint_move(
            q, goal, self.limits.joint_v_max_rad_s, self.limits.joint_a_max_rad_s2, model=self.model
        )

    def pose_move(self, q: np.ndarray, pose: Pose, frame: str):
        ik = self.model.ik(pose.position_array(), pose.quat_array(), frame, q)
        if ik.joints is None:
            raise PlanningError(
                f"no IK solution for the {frame} pose: {ik.reason}", reason=str(ik.reason)
            )
        return self.joint_move(q, ik.joints)

    def linear_move(self, q: np.ndarray, pose: Pose, frame: str):
        return plan_linear_move(
            self.model,
            q,
            (pose.position_array(), pose.quat_array()),
            v_max_m_s=self.linear_speed_m_s,
            frame=frame,
            limits=self.limits,
        )

    def check(self, q: np.ndarray, cut: Pose, offset: Pose | None) -> CheckResult:
        """Viability of a retrieval, searching the approach directions around the given one.

        candidate = some approach puts the cutter at the cut pose (an IK solution); viable =
        for that approach the offset pose (same distance back along it) is reachable and the
        straight line from it to the cut pose is feasible and free of self-collision. The
        search turns the approach about the cut pose's y axis (the leaf normal: the blade
        stays in the chamber's wide plane) and its x axis (tilt out of the blade plane), and
        flips it about its own axis (the chamber is symmetric). The first viable approach in
        order of increasing deviation is returned.
        """
        back_m = (
            0.0
            if offset is None
            else float(np.linalg.norm(offset.position_array() - cut.position_array()))
        )
        origin = cut.position_array()
        r_cut = Rotation.from_quat(cut.quat_array())
        first_reason = ""
        candidate = False
        for yaw, tilt, flip in self.approach_variants:
            r = r_cut * Rotation.from_euler("yxz", [yaw, tilt, flip])
            quat = r.as_quat()
            ik_cut = self.model.ik(origin, quat, "cutter", q, n_random_seeds=4)
            if ik_cut.joints is None:
                first_reason = first_reason or f"cut pose unreachable ({ik_cut.reason})"
                continue
            candidate = True
            cut_v = Pose.from_arrays(origin, quat)
            if offset is None:
                return CheckResult(True, "", True, cut_v, None, 0.0, (yaw, tilt, flip))
            z = r.as_matrix()[:, 2]
            off_v = Pose.from_arrays(origin - z * back_m, quat)
            ik_off = self.model.ik(
                off_v.position_array(), quat, "cutter", ik_cut.joints, n_random_seeds=4
            )
            if ik_off.joints is None:
                first_reason = first_reason or f"offset pose unreachable ({ik_off.reason})"
                continue
            try:
                line = self.linear_move(ik_off.joints, cut_v, "cutter")
            except PlanningError as exc:
                first_reason = first_reason or f"approach line infeasible: {exc}"
                continue
            stride = max(1, len(line.waypoints) // 8)
            if any(self.model.self_collision(w) for w in line.waypoints[::stride]):
                first_reason = first_reason or "approach line in self-collision"
                continue
            approach_s = float(self.joint_move(q, ik_off.joints).duration_s + line.duration_s)
            return CheckResult(True, "", True, cut_v, off_v, approach_s, (yaw, tilt, flip))
        return CheckResult(False, first_reason, candidate, None, None, 0.0, None)


@dataclass(frozen=True)
class CheckResult:
    viable: bool
    reason: str
    candidate: bool
    cut_pose: Pose | None
    offset_pose: Pose | None
    approach_s: float
    variant_rad: tuple[float, float, float] | None

    def detail(self) -> dict[str, object]:
        d: dict[str, object] = {"candidate": self.candidate}
        if self.variant_rad is not None:
            d["yaw_rad"], d["tilt_rad"], d["flip_rad"] = self.variant_rad
            d["approach_s"] = self.approach_s
        return d


def approach_variants(
    max_yaw_rad: float = np.radians(25), max_tilt_rad: float = np.radians(15), steps: int = 2
) -> list[tuple[float, float, float]]:
    """(yaw, tilt, flip) triples in order of increasing deviation from the nominal approach."""
    yaws = np.linspace(-max_yaw_rad, max_yaw_rad, 2 * steps + 1)
    tilts = np.linspace(-max_tilt_rad, max_tilt_rad, 2 * steps + 1)
    out = [(float(a), float(b), float(f)) for a in yaws for b in tilts for f in (0.0, np.pi)]
    out.sort(
        key=lambda v: (
            (abs(v[0]) / max(max_yaw_rad, 1e-9)) ** 2
            + (abs(v[1]) / max(max_tilt_rad, 1e-9)) ** 2
            + 0.01 * v[2]
        )
    )
    return out


def run(ctx: ServiceContext) -> None:
    from leafbot.services.world.layout import arm_model

    cfg = ctx.config.arm
    model = arm_model(ctx.config)
    planner = Planner(model, SPEEDS[cfg.speed], cfg.linear_speed_m_s)
    sim = SimArm(model.home_q)
    lock = threading.Lock()
    pub = ctx.bus.publisher(keys.ARM_STATE)
    clock = ctx.clock

    def reply(cmd: ArmCommand, ok: bool, reason: str = "", **kw) -> ArmReply:
        if not ok:
            log.info("rejected %s %s: %s", cmd.kind, cmd.command_id, reason)
        return ArmReply(
            header=pub.header("base"), command_id=cmd.command_id, accepted=ok, reason=reason, **kw
        )

    def handle(cmd: ArmCommand) -> ArmReply:
        with lock:
            now = clock.robot_s()
            q = sim.step(now).joints_rad
            if cmd.kind == "stop":
                sim.stop(now)
                return reply(cmd, True)
            try:
                if cmd.kind == "check":
                    if cmd.pose is None:
                        return reply(cmd, False, "check needs a cut pose")
                    res = planner.check(q, cmd.pose, cmd.offset_pose)
                    return reply(
                        cmd,
                        True,
                        res.reason,
                        viable=res.viable,
                        detail=res.detail(),
                        cut_pose=res.cut_pose,
                        offset_pose=res.offset_pose,
                    )
                if sim.moving:
                    return reply(cmd, False, f"busy with {sim.command_id}")
                if cmd.kind == "home":
                    traj = planner.joint_move(q, model.home_q)
                elif cmd.kind == "move_joints":
                    if cmd.joints_rad is None or len(cmd.joints_rad) != 6:
                        return reply(cmd, False, "move_joints needs 6 joint angles (rad)")
                    traj = planner.joint_move(q, np.asarray(cmd.joints_rad, dtype=float))
                elif cmd.kind in ("move_pose", "move_linear"):
                    if cmd.pose is None:
                        return reply(cmd, False, f"{cmd.kind} needs a pose")
                    move = planner.pose_move if cmd.kind == "move_pose" else planner.linear_move
                    traj = move(q, cmd.pose, cmd.frame)
                else:
                    return reply(cmd, False, f"unknown command {cmd.kind}")
            except ArmError as exc:
                return reply(cmd, False, str(exc))
            ok, why = sim.start(traj, cmd.command_id, now)
            return reply(cmd, ok, why, planned_duration_s=float(traj.duration_s))

    def publish() -> None:
        with lock:
            snap = sim.step(clock.robot_s())
        tool = model.fk(snap.joints_rad, "cutter")
        pub.put(
            ArmState(
                header=pub.header("base"),
                joints_rad=[float(v) for v in snap.joints_rad],
                tool_pose=Pose.from_arrays(tool.position, tool.quat_xyzw),
                moving=snap.moving,
                command_id=snap.command_id,
                phase=snap.phase,  # type: ignore[arg-type]
                fault_reason=snap.fault_reason,
                robot_time_s=clock.robot_s(),
                speed_preset=cfg.speed,
            )
        )

    ctx.bus.serve(keys.ARM_CMD, ArmCommand, handle)
    ctx.bus.declare_alive()
    log.info("arm ready (sim %s, speed %s)", cfg.variant, cfg.speed)
    RateLoop(cfg.state_rate_hz, ctx.stop).run(publish)
