"""The interface between the arm service and an arm: what a hardware backend implements.

The service owns planning (IK, viability, trapezoidal joint trajectories, straight lines as
dense joint trajectories) and calls the backend from one thread at `arm.state_rate_hz`:

- `start(trajectory, command_id, now_s) -> (accepted, reason)`: begin executing a joint
  trajectory that starts at the current joints; refuse (with the reason) while moving;
- `step(now_s) -> ArmSnapshot`: advance or poll, and report joints, whether moving, the active
  command id, its phase (idle | executing | succeeded | failed | aborted) and a fault reason;
- `stop(now_s, why)`: halt now (the service calls it within one control cycle of `stop`);
- `moving`: whether a trajectory is being executed.

`sim.SimArm` is the simulated backend (exact kinematic execution in robot time).

A kinova-ros backend (FACTS.md: the `/<arm>_driver/` node) would map these as follows; it is
not written, and nothing here has run against a real arm:

- `start`: stream `in/joint_velocity` at 100 Hz with the trajectory's velocity at each tick
  (degrees/s), closing the loop on `out/joint_state` with a small position gain; the driver
  stops the arm when the stream stops, which is also the fail-safe if this process dies.
  (`joints_action/joint_angles` is simpler but blends its own profile, so the planned,
  clearance-checked path would not be the executed one.)
- `step`: read the latest `out/joint_state` (radians, kinova-ros convention, as `arm fk`);
  `succeeded` when within tolerance of the goal after the trajectory's duration, `failed`
  when the tracking error exceeds a bound.
- `stop`: stop streaming and call `in/stop` (not a safety-rated stop: the e-stop is
  hardware), then `in/start` before the next command.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from .motion import JointTrajectory
from .sim import SimSnapshot

ArmSnapshot = SimSnapshot


@runtime_checkable
class ArmBackend(Protocol):
    @property
    def moving(self) -> bool: ...

    def start(
        self, trajectory: JointTrajectory, command_id: str, now_s: float
    ) -> tuple[bool, str]: ...

    def step(self, now_s: float) -> ArmSnapshot: ...

    def stop(self, now_s: float, why: str = "stop command") -> None: ...
