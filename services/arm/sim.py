"""The simulated arm: plays joint trajectories on a clock that is passed in (pure, testable).

One motion at a time: a new motion while one is executing is rejected (never mixed); `stop`
halts at the current joints at the next step (within one control cycle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .motion import JointTrajectory


@dataclass(frozen=True)
class SimSnapshot:
    joints_rad: np.ndarray
    moving: bool
    command_id: str
    phase: str  # idle | executing | succeeded | failed | aborted
    fault_reason: str


class SimArm:
    def __init__(self, q0: np.ndarray) -> None:
        self.q = np.array(q0, dtype=float)
        self.trajectory: JointTrajectory | None = None
        self.t_start_s = 0.0
        self.command_id = ""
        self.phase = "idle"
        self.fault_reason = ""

    @property
    def moving(self) -> bool:
        return self.trajectory is not None

    def start(self, trajectory: JointTrajectory, command_id: str, now_s: float) -> tuple[bool, str]:
        if self.trajectory is not None:
            return False, f"busy with {self.command_id}; stop it first"
        if not np.allclose(trajectory.start, self.q, atol=1e-6):
            return False, "trajectory does not start at the current joints"
        self.trajectory = trajectory
        self.t_start_s = now_s
        self.command_id = command_id
        self.phase = "executing"
        self.fault_reason = ""
        return True, ""

    def stop(self, now_s: float, why: str = "stop command") -> None:
        if self.trajectory is not None:
            self.step(now_s)
            self.trajectory = None
            self.phase = "aborted"
            self.fault_reason = why

    def step(self, now_s: float) -> SimSnapshot:
        traj = self.trajectory
        if traj is not None:
            t = now_s - self.t_start_s
            if t >= traj.duration_s:
                self.q = np.array(traj.goal, dtype=float)
                self.trajectory = None
                self.phase = "succeeded"
            else:
                self.q = np.array(traj.sample(max(0.0, t)), dtype=float)
        return SimSnapshot(
            self.q.copy(),
            self.trajectory is not None,
            self.command_id,
            self.phase,
            self.fault_reason,
        )
