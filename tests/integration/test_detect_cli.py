"""`leafbot detect` end to end, as a process: .npz, .ply, .mcap inputs, bad files."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from leafbot.bench.perception import make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene(11, "indoor")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, scene):
    folder = tmp_path_factory.mktemp("inputs")
    depth_mm = np.round(scene.depth_m * 1000).astype(np.uint16)
    np.savez(folder / "frame.npz", depth_mm=depth_mm, intrinsics=np.array(scene.intrinsics))
    np.savez(folder / "zeros.npz", depth_mm=np.zeros_like(depth_mm),
             intrinsics=np.array(scene.intrinsics))  # fmt: skip
    np.savez(folder / "mismatch.npz", depth_mm=depth_mm[:, :640],
             intrinsics=np.array(scene.intrinsics))  # fmt: skip
    (folder / "corrupt.npz").write_bytes(b"not a zip at all")
    (folder / "corrupt.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    import open3d as o3d

    from leafbot.services.perception.cloud import depth_to_points

    points, _ = depth_to_points(scene.depth_m, scene.intrinsics)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[::2]))
    o3d.io.write_point_cloud(str(folder / "cloud.ply"), cloud)
    return folder


def run(cmd: list[str], *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*cmd, "detect", *args], capture_output=True, text=True, timeout=120)


def test_npz_to_json_and_png(leafbot_cmd, inputs, tmp_path) -> None:
    proc = run(leafbot_cmd, str(inputs / "frame.npz"), str(inputs / "cloud.ply"),
               "--out", str(tmp_path), "--image")  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    data = json.loads((tmp_path / "frame.json").read_text())
    assert len(data["candidates"]) >= 10
    c = data["candidates"][0]
    assert len(c["position"]) == 3 and len(c["orientation"]) == 4 and len(c["size"]) == 3
    assert c["stem"] is None or len(c["stem"]) == 3
    hidden = [c["hidden_outline"] for c in data["candidates"]]
    assert all(0.0 <= h <= 1.0 for h in hidden) and min(hidden) < 0.05 < max(hidden)
    assert data["timing_ms"]["total"] > 0
    assert (tmp_path / "frame.png").stat().st_size > 1000
    cloud = json.loads((tmp_path / "cloud.json").read_text())
    assert len(cloud["candidates"]) >= 5
    assert all(c["hidden_outline"] is None for c in cloud["candidates"])  # no image


def test_stdout_and_paper_method(leafbot_cmd, inputs) -> None:
    proc = run(leafbot_cmd, str(inputs / "frame.npz"), "--method", "paper")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    # the paper's pipeline: clusters as oriented boxes, no stem point, its own stages timed
    assert len(data["candidates"]) >= 5
    for c in data["candidates"]:
        assert len(c["position"]) == 3 and 0.1 < c["position"][2] < 0.5
        assert np.linalg.norm(c["orientation"]) == pytest.approx(1.0, abs=1e-6)
        assert c["stem"] is None and c["points"] > 0 and 0.0 <= c["score"] <= 1.0
    assert {"total", "cluster", "boxes"} <= set(data["timing_ms"])


def test_bad_inputs_are_reported_not_crashed(leafbot_cmd, inputs, tmp_path) -> None:
    proc = run(leafbot_cmd, str(inputs / "zeros.npz"))
    assert proc.returncode == 0 and json.loads(proc.stdout)["candidates"] == []
    for name in ("mismatch.npz", "corrupt.npz", "corrupt.mcap", "missing.npz"):
        proc = run(leafbot_cmd, str(inputs / name), "--out", str(tmp_path))
        assert proc.returncode == 1, (name, proc.stderr)
        assert "Traceback" not in proc.stderr and name in proc.stderr
    proc = run(leafbot_cmd, str(inputs / "frame.npz"), "--set", "nonsense=1")
    assert proc.returncode == 2 and "nonsense" in proc.stderr


def test_two_inputs_of_one_name_and_the_services_parameters(leafbot_cmd, inputs, tmp_path) -> None:
    """A second input that would write a <stem>.json another wrote is not written (said);
    --service-params takes the service's parameters (perception.max_points too), and
    --set goes over them."""
    (tmp_path / "b").mkdir()
    twin = tmp_path / "b" / "frame.npz"
    twin.write_bytes((inputs / "frame.npz").read_bytes())
    proc = run(leafbot_cmd, str(inputs / "frame.npz"), str(twin), "--out", str(tmp_path / "o"))
    assert proc.returncode == 1 and f"{twin}: not written" in proc.stderr, proc.stderr
    assert "wrote" in proc.stderr and [p.name for p in (tmp_path / "o").iterdir()] == ["frame.json"]
    same = inputs / ".." / inputs.name / "frame.npz"  # one file named twice: one output
    again = run(leafbot_cmd, str(inputs / "frame.npz"), str(same), "--out", str(tmp_path / "o2"))
    assert again.returncode == 0, again.stderr
    proc = run(leafbot_cmd, str(inputs / "frame.npz"), "--service-params",
               "--set", "max_points=1000")  # fmt: skip
    assert proc.returncode == 1 and "exceed max_points=1000" in proc.stderr, proc.stderr
    config = tmp_path / "robot.toml"
    config.write_text("[perception]\nmax_points = 2000\n")
    proc = run(leafbot_cmd, str(inputs / "frame.npz"), "--service-params", "--config", str(config))
    assert proc.returncode == 1 and "exceed max_points=2000" in proc.stderr, proc.stderr
    proc = run(leafbot_cmd, str(inputs / "frame.npz"), "--config", str(config))
    assert proc.returncode == 2 and "--config is for --service-params" in proc.stderr


def test_mcap_frames(leafbot_cmd, scene, tmp_path) -> None:
    pytest.importorskip("mcap")
    from mcap.writer import Writer

    from leafbot.schemas import DepthFrame, Header, Intrinsics, NDArray, Pose, encode

    depth_mm = np.round(scene.depth_m * 1000).astype(np.uint16)
    path = tmp_path / "rec.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema = writer.register_schema("DepthFrame", "jsonschema", b"{}")
        channel = writer.register_channel("leafbot/r1/camera/depth", "msgpack", schema)
        for seq in range(3):
            frame = DepthFrame(
                header=Header(stamp_ns=seq, seq=seq, frame_id="camera", source="test"),
                depth=NDArray.from_numpy(depth_mm),
                intrinsics=Intrinsics(425.0, 425.0, 423.0, 240.0, 848, 480),
                camera_pose=Pose.from_arrays(np.zeros(3), np.array([0, 0, 0, 1.0])),
            )
            data = encode(frame)
            if seq == 1:  # one frame that does not decode: it is skipped, the rest is read
                data = data[: len(data) // 2]
            writer.add_message(channel, log_time=seq, data=data, publish_time=seq)
        writer.finish()
    out = tmp_path / "out"
    proc = run(leafbot_cmd, str(path), "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.glob("*.json")) == ["rec_00000.json", "rec_00002.json"]
    assert "skipped depth frame rec_00001" in proc.stderr


def test_bench_perception_writes_a_picture_of_each_scored_frame(leafbot_cmd, tmp_path) -> None:
    out = tmp_path / "pictures"
    proc = subprocess.run([*leafbot_cmd, "bench", "perception", "--seeds", "1000", "--ranges",
                           "indoor", "--methods", "default", "--images", str(out)],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    # what the false detections show and the reversed midribs, below the table
    assert "false detections (default, indoor): " in proc.stdout
    assert "midrib (default, indoor): " in proc.stdout
    from PIL import Image

    with Image.open(out / "indoor-1000-default.png") as image:
        assert image.format == "PNG"
        assert image.size[0] == 848 and image.size[1] > 480  # the frame and its caption
