"""Where the simulated canopy stands: shared by the world and the synthetic camera.

The canopy's centre is `distance_m` in front of the camera at the arm's home pose, facing
it, so that a trial starts (as the paper's did) with the tree in view of the home pose.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from leafbot.config import Config
from leafbot.services.arm.kinematics import ArmModel

from .canopy import Canopy, generate_canopy


def arm_model(config: Config) -> ArmModel:
    """The arm model with the configured cutter offset and camera mount."""
    cam = config.camera
    return ArmModel(
        config.arm.variant,
        cutter_offset=(np.array([0.0, 0.0, config.arm.cutter_offset_m]), np.array([0, 0, 0, 1.0])),
        camera_mount=(np.asarray(cam.mount_position_m), np.asarray(cam.mount_orientation)),
    )


def canopy_placement(
    config: Config, model: ArmModel | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(centre_m, facing) of the canopy in the base frame."""
    model = model or arm_model(config)
    cam = model.fk(model.home_q, "camera")
    z = Rotation.from_quat(cam.quat_xyzw).as_matrix()[:, 2]
    centre = np.asarray(cam.position) + z * config.world.distance_m
    return centre, -z


def make_canopy(config: Config, seed: int, model: ArmModel | None = None) -> Canopy:
    centre, facing = canopy_placement(config, model)
    return generate_canopy(seed, config.world.crop, centre_m=centre, facing=facing)
