"""The arm service: `arm/cmd` (home, move_joints, move_pose, move_linear, stop, check) and
`arm/state` at `arm.state_rate_hz`.

The backend here is the kinematic simulation (`sim.py`) on the Kinova model of
`kinematics.py`; a hardware backend (kinova-ros actions, or Kinova's SDK) implements the same
four calls: `joints()`, `execute(trajectory, command_id)`, `stop()`, `snapshot()`.
"""

from __future__ import annotations

import logging
import threading

import numpy as np
from leafbot.schemas import ArmCommand, ArmReply, ArmState, Pose, keys

from leafbot.runtime import RateLoop, ServiceContext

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

    def check(self, q: np.ndarray, cut: Pose, offset: Pose | None) -> tuple[bool, str, dict]:
        """Viability of a retrieval: candidate = the cut pose has an IK solution; viable =
        the offset pose too, and the straight line between them is feasible."""
        detail: dict[str, object] = {"candidate": False}
        ik_cut = self.model.ik(cut.position_array(), cut.quat_array(), "cutter", q)
        if ik_cut.joints is None:
            return False, f"cut pose unreachable ({ik_cut.reason})", detail
        detail["candidate"] = True
        if offset is None:
            return True, "", detail
        ik_off = self.model.ik(offset.position_array(), offset.quat_array(), "cutter", q)
        if ik_off.joints is None:
            return False, f"offset pose unreachable ({ik_off.reason})", detail
        try:
            line = self.linear_move(ik_off.joints, cut, "cutter")
        except PlanningError as exc:
            return False, f"approach line infeasible: {exc}", detail
        if any(self.model.self_collision(w) for w in line.waypoints):
            return False, "approach line in self-collision", detail
        approach = self.joint_move(q, ik_off.joints)
        detail["approach_s"] = float(approach.duration_s + line.duration_s)
        return True, "", detail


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
                    viable, why, detail = planner.check(q, cmd.pose, cmd.offset_pose)
                    return reply(cmd, True, why, viable=viable, detail=detail)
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
