"""Perception's input files: damaged archives, clouds and recordings give a clear error
(or the frames that stand), never a traceback or a cloud filled out with zeros."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from leafbot.services.perception import io
from leafbot.services.perception.io import InputFileError

DEPTH = (np.arange(48 * 64, dtype=np.uint16).reshape(48, 64) % 500) + 300
INTRINSICS = np.array([60.0, 60.0, 32.0, 24.0, 64, 48])


def _npz(path, compressed: bool = False):
    (np.savez_compressed if compressed else np.savez)(path, depth_mm=DEPTH, intrinsics=INTRINSICS)
    return path


@pytest.mark.parametrize("compressed", [False, True])
def test_a_cut_short_or_damaged_npz_is_an_input_error(tmp_path, compressed: bool) -> None:
    whole = _npz(tmp_path / "whole.npz", compressed).read_bytes()
    frame = io.read_npz(tmp_path / "whole.npz")
    assert frame.depth_m.shape == (48, 64) and frame.intrinsics.width_px == 64
    cut = tmp_path / "cut.npz"
    cut.write_bytes(whole[: len(whole) // 2])  # a zip's directory is at its end
    with pytest.raises(InputFileError, match=r"not a readable \.npz archive"):
        io.read_input(cut)
    damaged = bytearray(whole)
    damaged[len(whole) // 3 : len(whole) // 3 + 200] = bytes(200)  # inside the depth array
    (tmp_path / "damaged.npz").write_bytes(bytes(damaged))
    with pytest.raises(InputFileError, match=r"not a readable \.npz archive"):
        io.read_input(tmp_path / "damaged.npz")


def _ply(n: int, body_points: int | None = None, ascii_: bool = False) -> bytes:
    head = (f"ply\nformat {'ascii' if ascii_ else 'binary_little_endian'} 1.0\n"
            f"element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
            "end_header\n").encode()  # fmt: skip
    pts = np.column_stack([np.linspace(-0.1, 0.1, n), np.zeros(n), np.full(n, 0.4)])
    pts = pts[: n if body_points is None else body_points].astype(np.float32)
    if ascii_:
        return head + "".join(f"{x} {y} {z}\n" for x, y, z in pts).encode()
    return head + pts.tobytes()


def test_a_cut_short_cloud_is_refused_not_filled_out_with_zeros(tmp_path, capfd) -> None:
    pytest.importorskip("open3d")
    (tmp_path / "whole.ply").write_bytes(_ply(100))
    frame = io.read_input(tmp_path / "whole.ply")[0]
    assert frame.points_m.shape == (100, 3) and np.all(frame.points_m[:, 2] > 0.39)
    (tmp_path / "cut.ply").write_bytes(_ply(100, body_points=60))
    with pytest.raises(InputFileError, match=r"header says 100 points of 12 bytes.*truncated"):
        io.read_input(tmp_path / "cut.ply")
    (tmp_path / "cut_ascii.ply").write_bytes(_ply(100, body_points=60, ascii_=True))
    with pytest.raises(InputFileError, match="header says 100 points, the file holds 60 rows"):
        io.read_input(tmp_path / "cut_ascii.ply")
    pcd = (b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 100\n"
           b"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 100\nDATA binary\n")  # fmt: skip
    (tmp_path / "cut.pcd").write_bytes(pcd + np.zeros((60, 3), np.float32).tobytes())
    with pytest.raises(InputFileError, match="truncated"):
        io.read_input(tmp_path / "cut.pcd")
    (tmp_path / "empty.ply").write_bytes(_ply(0))  # an empty cloud: no points, no error
    assert len(io.read_input(tmp_path / "empty.ply")[0].points_m) == 0
    (tmp_path / "zero.ply").write_bytes(b"")
    with pytest.raises(InputFileError, match="an empty file"):
        io.read_input(tmp_path / "zero.ply")
    (tmp_path / "noise.pcd").write_bytes(struct.pack("<8d", *range(8)))
    with pytest.raises(InputFileError, match="not a PLY / PCD point cloud"):
        io.read_input(tmp_path / "noise.pcd")
    # nothing of Open3D's on stdout, where `leafbot detect` writes its JSON
    assert capfd.readouterr().out == ""


def _recording(path, frames: int, with_depth: bool = True) -> None:
    from mcap.writer import Writer

    from leafbot.schemas import DepthFrame, Header, Intrinsics, NDArray, Pose, encode

    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=1024)  # a chunk per frame
        writer.start()
        schema = writer.register_schema("DepthFrame", "jsonschema", b"{}")
        topic = "leafbot/r1/camera/depth" if with_depth else "leafbot/r1/arm/state"
        channel = writer.register_channel(topic, "msgpack", schema)
        for seq in range(frames):
            frame = DepthFrame(
                header=Header(stamp_ns=seq, seq=seq, frame_id="camera", source="test"),
                depth=NDArray.from_numpy(DEPTH),
                intrinsics=Intrinsics(60.0, 60.0, 32.0, 24.0, 64, 48),
                camera_pose=Pose.from_arrays(np.zeros(3), np.array([0, 0, 0, 1.0])),
            )
            writer.add_message(channel, log_time=seq, data=encode(frame), publish_time=seq)
        writer.finish()


def test_a_cut_short_recording_gives_the_frames_before_the_cut(tmp_path, caplog) -> None:
    pytest.importorskip("mcap")
    path = tmp_path / "rec.mcap"
    _recording(path, 4)
    assert [f.name for f in io.read_input(path)] == [f"rec_{i:05d}" for i in range(4)]
    whole = path.read_bytes()
    path.write_bytes(whole[: int(len(whole) * 0.8)])  # the footer and the last chunk gone
    frames = io.read_input(path)
    assert [f.name for f in frames] == ["rec_00000", "rec_00001", "rec_00002"]
    assert frames[0].depth_m.shape == (48, 64)
    assert "cut short" in caplog.text and "the 3 depth frame(s) before it stand" in caplog.text


def test_a_recording_without_depth_frames_says_so(tmp_path) -> None:
    pytest.importorskip("mcap")
    _recording(tmp_path / "arm.mcap", 2, with_depth=False)
    with pytest.raises(InputFileError, match="no depth frames on leafbot/\\*/camera/depth"):
        io.read_input(tmp_path / "arm.mcap")


def test_a_cut_short_cloud_with_more_elements_than_its_points_is_refused(tmp_path) -> None:
    """MeshLab and PCL write `element face 0` or `element camera 1` after the vertices:
    the vertices' bytes (or rows) are still a lower bound of the body."""
    pytest.importorskip("open3d")
    for ascii_ in (False, True):
        whole = _ply(100, ascii_=ascii_).replace(b"end_header", b"element face 0\n"
                                                  b"property list uchar int vertex_indices\n"
                                                  b"end_header")  # fmt: skip
        (tmp_path / "whole.ply").write_bytes(whole)
        assert io.read_input(tmp_path / "whole.ply")[0].points_m.shape == (100, 3)
        (tmp_path / "cut.ply").write_bytes(whole[: len(whole) - 10 * (12 if not ascii_ else 20)])
        with pytest.raises(InputFileError, match="truncated"):
            io.read_input(tmp_path / "cut.ply")
