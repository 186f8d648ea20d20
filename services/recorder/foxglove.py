"""`leafbot mcap export-foxglove`: a recording the Foxglove app shows in 3D.

Foxglove does not decode msgpack, so the export converts what it can draw into the
well-known protobuf schemas (`foxglove-schemas-protobuf`):

- ``/<robot>/camera/points``: foxglove.PointCloud in frame ``camera``, from camera/depth;
- ``/<robot>/perception/leaves``: foxglove.SceneUpdate in frame ``base``: a box and a
  midrib arrow per candidate (and a sphere at the stem), the orchestrator's target
  (orchestrator/state target_id) in orange, the others in green;
- ``/tf``: foxglove.FrameTransform base->tool (arm/state tool_pose) and tool->camera
  (DepthFrame.camera_pose relative to the latest tool pose);
- ``/<robot>/arm/tool_pose``: foxglove.PoseInFrame in frame ``base``.

Log times are the recorded ones; message timestamps are the header stamps.
"""

from __future__ import annotations

import importlib
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from leafbot.schemas import ArmState, DepthFrame, LeafCandidates, OrchestratorState, Pose, keys

from .errors import MessageError, OutputExists, RecorderError
from .reading import Recording, decode_recorded

TF_TOPIC = "/tf"
BASE, TOOL, CAMERA = "base", "tool", "camera"


_PB_MODULES = (
    "ArrowPrimitive",
    "Color",
    "CubePrimitive",
    "FrameTransform",
    "KeyValuePair",
    "PackedElementField",
    "PointCloud",
    "Pose",
    "PoseInFrame",
    "Quaternion",
    "SceneEntity",
    "SceneEntityDeletion",
    "SceneUpdate",
    "SpherePrimitive",
    "Vector3",
)


def _pb() -> dict:
    """The protobuf modules (by ``<Name>_pb2``) and the writer, or an error saying what to
    install."""
    try:
        mods = {
            f"{n}_pb2": importlib.import_module(f"foxglove_schemas_protobuf.{n}_pb2")
            for n in _PB_MODULES
        }
        from mcap_protobuf.writer import Writer
    except ImportError as exc:
        raise RecorderError(
            f"export-foxglove needs foxglove-schemas-protobuf and mcap-protobuf-support "
            f"(pip install 'leafbot[record]'): {exc}"
        ) from exc
    mods["Writer"] = Writer
    return mods


# --- pure conversions (numpy in, arrays out) --------------------------------------------


def depth_to_points(frame: DepthFrame, max_points: int) -> np.ndarray:
    """(N, 3) float32 points in the camera frame from a depth image, decimated on a grid."""
    depth = frame.depth.to_numpy()
    h, w = depth.shape
    step = max(1, math.ceil(math.sqrt(h * w / max(1, max_points))))
    d = depth[::step, ::step].astype(np.float32) * np.float32(frame.depth_scale_m)
    vs, us = np.mgrid[0:h:step, 0:w:step]
    valid = d > 0
    z = d[valid]
    intr = frame.intrinsics
    x = (us[valid].astype(np.float32) - intr.cx) * z / intr.fx
    y = (vs[valid].astype(np.float32) - intr.cy) * z / intr.fy
    pts = np.stack([x, y, z], axis=1).astype(np.float32)
    if len(pts) > max_points:
        pts = pts[:: math.ceil(len(pts) / max_points)]
    return pts


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    qv = np.array([*v, 0.0])
    conj = np.array([-q[0], -q[1], -q[2], q[3]])
    return _quat_mul(_quat_mul(q, qv), conj)[:3]


def relative_pose(parent: Pose, child: Pose) -> Pose:
    """`child` expressed in `parent`'s frame (both given in the same frame): inv(P) * C."""
    qp = parent.quat_array() / np.linalg.norm(parent.quat_array())
    qc = child.quat_array() / np.linalg.norm(child.quat_array())
    inv = np.array([-qp[0], -qp[1], -qp[2], qp[3]])
    t = _quat_rotate(inv, child.position_array() - parent.position_array())
    return Pose.from_arrays(t, _quat_mul(inv, qc))


# --- protobuf builders ------------------------------------------------------------------


@dataclass
class _Exporter:
    pb: dict
    writer: object
    robot: str
    max_points: int
    counts: dict[str, int] = field(default_factory=dict)
    tool_pose: Pose | None = None
    target_id: int | None = None

    def _ts(self, ns: int):
        from google.protobuf.timestamp_pb2 import Timestamp

        t = Timestamp()
        t.FromNanoseconds(int(ns))
        return t

    def _pose(self, p: Pose):
        pb = self.pb
        return pb["Pose_pb2"].Pose(
            position=pb["Vector3_pb2"].Vector3(x=p.position[0], y=p.position[1], z=p.position[2]),
            orientation=pb["Quaternion_pb2"].Quaternion(
                x=p.orientation[0], y=p.orientation[1], z=p.orientation[2], w=p.orientation[3]
            ),
        )

    def _write(self, topic: str, msg, log_ns: int, stamp_ns: int) -> None:
        self.writer.write_message(topic, msg, log_time=log_ns, publish_time=stamp_ns)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _tf(self, parent: str, child: str, pose: Pose, log_ns: int, stamp_ns: int) -> None:
        pb = self.pb
        p = self._pose(pose)
        msg = pb["FrameTransform_pb2"].FrameTransform(
            timestamp=self._ts(stamp_ns),
            parent_frame_id=parent,
            child_frame_id=child,
            translation=p.position,
            rotation=p.orientation,
        )
        self._write(TF_TOPIC, msg, log_ns, stamp_ns)

    def arm_state(self, m: ArmState, log_ns: int) -> None:
        stamp = m.header.stamp_ns
        self.tool_pose = m.tool_pose
        self._tf(BASE, TOOL, m.tool_pose, log_ns, stamp)
        msg = self.pb["PoseInFrame_pb2"].PoseInFrame(
            timestamp=self._ts(stamp), frame_id=BASE, pose=self._pose(m.tool_pose)
        )
        self._write(f"/{self.robot}/arm/tool_pose", msg, log_ns, stamp)

    def depth(self, m: DepthFrame, log_ns: int) -> None:
        pb = self.pb
        stamp = m.header.stamp_ns
        if self.tool_pose is not None:
            self._tf(TOOL, CAMERA, relative_pose(self.tool_pose, m.camera_pose), log_ns, stamp)
        else:  # no arm state yet: hang the camera off the base directly
            self._tf(BASE, CAMERA, m.camera_pose, log_ns, stamp)
        pts = depth_to_points(m, self.max_points)
        f32 = pb["PackedElementField_pb2"].PackedElementField.FLOAT32
        fields = [
            pb["PackedElementField_pb2"].PackedElementField(name=n, offset=4 * i, type=f32)
            for i, n in enumerate("xyz")
        ]
        msg = pb["PointCloud_pb2"].PointCloud(
            timestamp=self._ts(stamp),
            frame_id=CAMERA,
            pose=self._pose(Pose(position=(0.0, 0.0, 0.0))),
            point_stride=12,
            fields=fields,
            data=pts.tobytes(),
        )
        self._write(f"/{self.robot}/camera/points", msg, log_ns, stamp)

    def candidates(self, m: LeafCandidates, log_ns: int) -> None:
        pb = self.pb
        stamp = m.header.stamp_ns
        color = pb["Color_pb2"].Color
        entities = []
        for c in m.candidates:
            target = c.candidate_id == self.target_id
            rgba = (
                color(r=1.0, g=0.5, b=0.0, a=0.9) if target else color(r=0.1, g=0.8, b=0.2, a=0.5)
            )
            length, width, thick = (max(float(v), 0.002) for v in c.size_m)
            pose = self._pose(c.pose_base)
            cube = pb["CubePrimitive_pb2"].CubePrimitive(
                pose=pose, size=pb["Vector3_pb2"].Vector3(x=length, y=width, z=thick), color=rgba
            )
            arrow = pb["ArrowPrimitive_pb2"].ArrowPrimitive(  # along the midrib (leaf x)
                pose=pose,
                shaft_length=0.6 * length,
                shaft_diameter=0.003,
                head_length=0.25 * length,
                head_diameter=0.008,
                color=rgba,
            )
            spheres = []
            if c.stem_base is not None:
                sx, sy, sz = c.stem_base
                spheres.append(
                    pb["SpherePrimitive_pb2"].SpherePrimitive(
                        pose=self._pose(Pose(position=(sx, sy, sz))),
                        size=pb["Vector3_pb2"].Vector3(x=0.008, y=0.008, z=0.008),
                        color=color(r=1.0, g=0.1, b=0.1, a=1.0),
                    )
                )
            entities.append(
                pb["SceneEntity_pb2"].SceneEntity(
                    timestamp=self._ts(stamp),
                    frame_id=BASE,
                    id=f"leaf-{c.candidate_id}",
                    cubes=[cube],
                    arrows=[arrow],
                    spheres=spheres,
                    metadata=[
                        _kv(pb, "candidate_id", str(c.candidate_id)),
                        _kv(pb, "score", f"{c.score:.3f}"),
                        _kv(pb, "points", str(c.points)),
                        _kv(pb, "target", "yes" if target else "no"),
                    ],
                )
            )
        deletion = pb["SceneEntityDeletion_pb2"].SceneEntityDeletion(
            timestamp=self._ts(stamp), type=pb["SceneEntityDeletion_pb2"].SceneEntityDeletion.ALL
        )
        msg = pb["SceneUpdate_pb2"].SceneUpdate(deletions=[deletion], entities=entities)
        self._write(f"/{self.robot}/perception/leaves", msg, log_ns, stamp)


def _kv(pb, key: str, value: str):
    return pb["KeyValuePair_pb2"].KeyValuePair(key=key, value=value)


def export(src: str | Path, dst: str | Path, max_points: int = 60000) -> dict[str, int]:
    """Write the Foxglove view of `src` to the new file `dst`; messages written per topic."""
    pb = _pb()
    dst = Path(dst)
    if dst.exists():
        raise OutputExists(dst)
    suffixes = (
        keys.ARM_STATE,
        keys.CAMERA_DEPTH,
        keys.PERCEPTION_CANDIDATES,
        keys.ORCHESTRATOR_STATE,
    )
    with Recording(src) as rec, dst.open("xb") as f:
        writer = pb["Writer"](f, profile="leafbot-foxglove")
        ex: _Exporter | None = None
        try:
            for r in rec.messages([f"{keys.ROOT}/*/{s}" for s in suffixes]):
                try:
                    msg = decode_recorded(r, src)
                except MessageError as exc:
                    print(f"leafbot mcap export-foxglove: skipped: {exc}", file=sys.stderr)
                    continue
                if ex is None:
                    robot = keys.suffix_of(r.key)[0]
                    ex = _Exporter(pb, writer, robot, max_points)
                try:
                    if isinstance(msg, ArmState):
                        ex.arm_state(msg, r.log_time_ns)
                    elif isinstance(msg, DepthFrame):
                        ex.depth(msg, r.log_time_ns)
                    elif isinstance(msg, LeafCandidates):
                        ex.candidates(msg, r.log_time_ns)
                    elif isinstance(msg, OrchestratorState):
                        ex.target_id = msg.target_id
                except ValueError as exc:  # its arrays do not hold what it says (NDArray)
                    print(
                        f"leafbot mcap export-foxglove: skipped {r.key} at {r.log_time_ns}: {exc}",
                        file=sys.stderr,
                    )
        finally:
            writer.finish()
        if rec.damage is not None:
            print(f"leafbot mcap export-foxglove: warning: {rec.damage}", file=sys.stderr)
    return dict(ex.counts) if ex else {}


def export_command(src: str, dst: str, max_points: int = 60000) -> int:
    try:
        counts = export(src, dst, max_points)
    except RecorderError as exc:
        print(f"leafbot mcap export-foxglove: {exc}", file=sys.stderr)
        return 1
    for topic, n in sorted(counts.items()):
        print(f"{topic:<40}{n:>8}")
    print(f"wrote {dst} (open it in the Foxglove app: 3D panel, fixed frame 'base')")
    return 0
