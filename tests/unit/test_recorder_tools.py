"""Replay timing and selection, diff, Foxglove export and sweep, on small synthetic files."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from PIL import Image

from leafbot.schemas import LeafCandidate, LeafCandidates, Pose, TrialEvent, encode
from leafbot.services.recorder import synthetic
from leafbot.services.recorder.diff import diff
from leafbot.services.recorder.errors import OutputExists, UsageError
from leafbot.services.recorder.foxglove import export, relative_pose
from leafbot.services.recorder.replay import (
    PauseControl,
    Remapper,
    ReplayOptions,
    _declare_ahead,
    attempt_range,
    replay,
)
from leafbot.services.recorder.service import Recorder
from leafbot.services.recorder.sweep import parse_grid, sweep, write_heatmap
from leafbot.services.recorder.writer import SessionWriter

T0 = 1_700_000_000_000_000_000
MS = 1_000_000


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


def arm_file(path: Path, n: int = 10, step_ms: int = 100) -> Path:
    with SessionWriter(path) as w:
        for i in range(n):
            t = T0 + i * step_ms * MS
            w.write("leafbot/r1/arm/state", encode(synthetic.arm_state(i + 1, t)), t)
            if i % 2 == 0:
                w.write("leafbot/r1/camera/depth", encode(synthetic.leaf_frame(i + 1, t)), t + MS)
    return path


def test_replay_keeps_recorded_timing_scaled_by_rate(tmp_path: Path) -> None:
    path = arm_file(tmp_path / "a.mcap")
    for rate in (1.0, 2.0):
        clock = FakeClock()
        sent: list[tuple[float, str]] = []
        stats = replay(
            path,
            lambda k, b, c=clock, s=sent: s.append((c(), k)),
            ReplayOptions(rate=rate, keys=["**/arm/*"]),
            clock=clock,
            sleep=clock.sleep,
        )
        times = [t - 100.0 for t, _ in sent]
        assert stats.messages == 10 and {k for _, k in sent} == {"leafbot/r1/arm/state"}
        assert times == pytest.approx([i * 0.1 / rate for i in range(10)])
        assert stats.span_s == pytest.approx(0.9)


class FakePublisher:
    def __init__(self, matching: bool) -> None:
        self.matching_status = type("Status", (), {"matching": matching})()


def test_replay_declares_its_keys_first_and_names_those_no_subscriber_matched(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = arm_file(tmp_path / "a.mcap")
    for matched in ({"leafbot/r1/arm/state", "leafbot/r1/camera/depth"}, {"leafbot/r1/arm/state"}):
        publishers: dict[str, FakePublisher] = {}
        caplog.clear()
        _declare_ahead(
            str(path),
            ReplayOptions(),
            lambda k, b, pubs=publishers, m=matched: pubs.setdefault(k, FakePublisher(k in m)),
            publishers,
            settle_s=0.05,
        )
        assert set(publishers) == {"leafbot/r1/arm/state", "leafbot/r1/camera/depth"}
        warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
        if len(matched) == 2:
            assert not warned
        else:
            assert len(warned) == 1 and "1 of 2" in warned[0], warned
            assert "leafbot/r1/camera/depth" in warned[0] and "arm/state" not in warned[0]


def test_replay_max_speed_range_remap_and_loop(tmp_path: Path) -> None:
    path = arm_file(tmp_path / "a.mcap")
    sent: list[str] = []
    stats = replay(
        path,
        lambda k, b: sent.append(k),
        ReplayOptions(
            rate=float("inf"),
            start="0.25",
            end="0.65",
            exclude=["**/camera/**"],
            remap=["leafbot/r1=leafbot/r9"],
            loop=False,
        ),
    )
    assert sent == ["leafbot/r9/arm/state"] * 4  # 0.3, 0.4, 0.5, 0.6 s
    assert stats.speed > 1
    control = PauseControl()
    count = [0]

    def pub(k: str, b: bytes) -> None:
        count[0] += 1
        if count[0] == 35:
            control.quit.set()

    stats = replay(path, pub, ReplayOptions(rate=float("inf"), loop=True), control=control)
    assert count[0] == 35 and stats.loops == 3


def test_replay_pauses_and_resumes(tmp_path: Path) -> None:
    path = arm_file(tmp_path / "a.mcap", n=4)
    control = PauseControl()
    control.pause()
    sent: list[str] = []
    t = threading.Thread(
        target=replay,
        args=(path, lambda k, b: sent.append(k), ReplayOptions(rate=50.0)),
        kwargs={"control": control},
    )
    t.start()
    threading.Event().wait(0.3)
    assert sent == []  # paused before the first message
    control.toggle()
    t.join(5)
    assert len(sent) == 6


def test_remap_rules() -> None:
    r = Remapper(["leafbot/r1/camera=leafbot/r1/camera_replayed", "leafbot/r1=leafbot/r2"])
    assert r("leafbot/r1/camera/depth") == "leafbot/r1/camera_replayed/depth"
    assert r("leafbot/r1/arm/state") == "leafbot/r2/arm/state"
    assert r("leafbot/r10/arm/state") == "leafbot/r10/arm/state"
    for bad in ("nope", "a/*=b", "=b"):
        with pytest.raises(UsageError):
            Remapper([bad])
    with pytest.raises(UsageError, match="'leafbot/r#' is not a key"):
        Remapper(["leafbot/r1=leafbot/r#"])  # (was a ZError traceback at the first message)


def _event(t: int, attempt: int, to_state: str, reason: str = "") -> TrialEvent:
    return TrialEvent(
        header=synthetic.header(attempt, t, "orchestrator"),
        trial=1,
        attempt=attempt,
        event="x",
        from_state="?",
        to_state=to_state,
        reason=reason,
        data={"target_id": 7},
    )


def test_attempt_metadata_and_replay_of_one_attempt(tmp_path: Path) -> None:
    path = tmp_path / "att.mcap"
    rec = Recorder(SessionWriter(path), exclude=[])
    ev = "leafbot/r1/orchestrator/events"
    plan = [
        (0, 1, "CHECK"),
        (300, 1, "SELECT"),
        (310, 2, "CHECK"),
        (600, 2, "DONE"),
        (700, 3, "CHECK"),
    ]
    for ms, a, state in plan:
        rec.writer.write(ev, encode(_event(T0 + ms * MS, a, state, "cut")), T0 + ms * MS)
        rec._attempt_metadata(encode(_event(T0 + ms * MS, a, state, "cut")))
    for i in range(10):
        t = T0 + i * 100 * MS
        rec.writer.write("leafbot/r1/arm/state", encode(synthetic.arm_state(i, t)), t)
    rec.close()
    a0, a1, entry = attempt_range(path, "2")
    assert (a0, a1) == (T0 + 310 * MS, T0 + 600 * MS)
    assert entry["candidate_id"] == "7" and entry["outcome"] == "cut"
    assert attempt_range(path, "1.3")[2]["outcome"].startswith("unfinished")
    with pytest.raises(UsageError):
        attempt_range(path, "9")
    sent: list[str] = []
    replay(
        path,
        lambda k, b: sent.append(k),
        ReplayOptions(rate=float("inf"), attempt="2", keys=["**/arm/*"]),
    )
    assert len(sent) == 3  # 400, 500, 600 ms


def _candidates(t: int, frame_ns: int, positions: list[tuple[float, float, float]]):
    cands = [
        LeafCandidate(
            candidate_id=i,
            pose_camera=Pose(position=p),
            pose_base=Pose(position=p),
            size_m=(0.09, 0.05, 0.004),
            points=300,
            score=0.5,
        )
        for i, p in enumerate(positions)
    ]
    return LeafCandidates(
        header=synthetic.header(1, t, "perception"),
        frame_seq=1,
        frame_stamp_ns=frame_ns,
        camera_pose=Pose(position=(0.0, 0.0, 0.0)),
        method="paper",
        candidates=cands,
        timing_ms={"total": 10.0 + t % 7},
    )


def test_diff_pairs_candidates_by_frame_and_reports_pose_differences(tmp_path: Path) -> None:
    key = "leafbot/r1/perception/candidates"
    pos = [(0.0, 0.0, 0.3), (0.1, 0.0, 0.3)]
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    for path, shift, t_off in ((a, 0.0, 0), (b, 0.0, 5 * MS), (c, 0.003, 0)):
        with SessionWriter(path) as w:
            for i in range(4):
                moved = [(x + shift, y, z) for x, y, z in pos]
                m = _candidates(T0 + i * 100 * MS + t_off, T0 + i * 100 * MS, moved)
                w.write(key, encode(m), T0 + i * 100 * MS + t_off)
    same = diff(a, b, [key])
    assert len(same) == 1 and same[0].same and same[0].identical == 4
    d = diff(a, c, ["**/perception/candidates"])[0]
    assert not d.same and d.different == 4 and d.matched == 8
    assert d.position_mm["mean"] == pytest.approx(3.0, abs=1e-6)


def test_foxglove_export_uses_well_known_protobuf_schemas(tmp_path: Path) -> None:
    src = tmp_path / "s.mcap"
    with SessionWriter(src) as w:
        w.write("leafbot/r1/arm/state", encode(synthetic.arm_state(1, T0)), T0)
        w.write("leafbot/r1/camera/depth", encode(synthetic.leaf_frame(1, T0 + MS)), T0 + MS)
        w.write(
            "leafbot/r1/perception/candidates",
            encode(_candidates(T0 + 2 * MS, T0 + MS, [(0.0, 0.0, 0.3)])),
            T0 + 2 * MS,
        )
    out = tmp_path / "fox.mcap"
    counts = export(src, out, max_points=5000)
    assert counts["/tf"] == 2 and counts["/r1/camera/points"] == 1
    with out.open("rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        names = {s.schemas[c.schema_id].name: c for c in s.channels.values()}
        assert set(names) == {
            "foxglove.FrameTransform",
            "foxglove.PointCloud",
            "foxglove.SceneUpdate",
            "foxglove.PoseInFrame",
        }
        assert all(c.message_encoding == "protobuf" for c in names.values())
        assert all(s.schemas[c.schema_id].encoding == "protobuf" for c in names.values())
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    with out.open("rb") as f:
        for _, _ch, m in make_reader(f).iter_messages(topics=["/r1/camera/points"]):
            pc = PointCloud.FromString(m.data)
            pts = np.frombuffer(pc.data, np.float32).reshape(-1, 3)
            assert pc.frame_id == "camera" and 0 < len(pts) <= 5000
            assert pts[:, 2].min() == pytest.approx(0.28, abs=0.002)
    with pytest.raises(OutputExists):
        export(src, out)


def test_relative_pose_inverts_the_parent() -> None:
    s = np.sqrt(0.5)
    tool = Pose(position=(1.0, 0.0, 0.0), orientation=(0.0, 0.0, s, s))  # 90 deg about z
    cam = Pose(position=(1.0, 1.0, 0.0), orientation=(0.0, 0.0, s, s))
    rel = relative_pose(tool, cam)
    assert rel.position == pytest.approx((1.0, 0.0, 0.0))
    assert rel.orientation == pytest.approx((0.0, 0.0, 0.0, 1.0))


def test_parse_grid() -> None:
    g = parse_grid(["eps_m=0.004,0.006", "min_points=5:15:5", "crop_first=true,false"])
    assert g == {"eps_m": [0.004, 0.006], "min_points": [5, 10, 15], "crop_first": [True, False]}
    assert parse_grid(["voxel_m=0.002:0.004:0.001"])["voxel_m"] == [0.002, 0.003, 0.004]
    for bad in (["eps_m"], ["eps_m=1:0:1"], ["eps_m=a,b"], [], ["eps_m=0.1:inf:0.1"]):
        with pytest.raises(UsageError):
            parse_grid(bad)


def test_sweep_scores_against_truth_and_writes_a_heat_map(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with SessionWriter(path) as w:
        w.write("leafbot/r1/world/truth", encode(synthetic.leaf_truth(1, T0)), T0)
        for i in range(2):
            t = T0 + (i + 1) * 100 * MS
            w.write("leafbot/r1/camera/depth", encode(synthetic.leaf_frame(i, t, noise_mm=1)), t)
    grid = parse_grid(["eps_m=0.006,0.012", "min_cluster_points=40,3000"])
    progress: list[int] = []
    scores = sweep(path, grid, progress=lambda d, n, e: progress.append(d))
    assert progress[-1] == 8
    by = {(s.params["eps_m"], s.params["min_cluster_points"]): s for s in scores}
    good = by[(0.006, 40)]
    assert good.frames == 2 and good.precision == 1.0 and good.recall == 1.0
    assert good.row()["position_error_mm"] < 5
    assert by[(0.006, 3000)].detections == 0 and by[(0.006, 3000)].f1 == 0.0
    png = write_heatmap(scores, grid, tmp_path / "h.png")
    assert Image.open(png).size[0] > 100
    with pytest.raises(UsageError, match="unknown"):
        sweep(path, {"no_such_param": [1]})


def test_a_damaged_summary_section_never_stops_info_or_reading(tmp_path: Path) -> None:
    """Every byte of the summary section corrupted in turn: `info` falls back to reading
    the data section (a record length running past the end raised struct.error there)."""
    from leafbot.services.recorder.inspect import info
    from leafbot.services.recorder.reading import Recording

    path = tmp_path / "good.mcap"
    t0 = 1_700_000_000_000_000_000
    with SessionWriter(path) as w:
        for i in range(5):
            w.write("leafbot/r1/arm/state", encode(synthetic.arm_state(i + 1, t0 + i)), t0 + i)
    data = path.read_bytes()
    summary_start = int.from_bytes(data[-28:-20], "little")  # the footer's first field
    assert 0 < summary_start < len(data) - 28
    bad = tmp_path / "bad.mcap"
    for offset in range(summary_start, len(data) - 8):
        damaged = bytearray(data)
        damaged[offset] ^= 0x9D
        bad.write_bytes(damaged)
        got = info(bad)  # (raises nothing)
        assert got["messages"] == 5, (offset, got)
        assert sum(1 for _ in Recording(bad).messages()) == 5


def test_foxglove_export_skips_a_frame_whose_array_is_broken(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import msgspec

    from leafbot.schemas.types import NDArray

    good = synthetic.leaf_frame(1, T0)
    broken = msgspec.structs.replace(
        synthetic.leaf_frame(2, T0 + MS), depth=NDArray(dtype="uint16", shape=[480, 848], data=b"")
    )
    src = tmp_path / "s.mcap"
    with SessionWriter(src) as w:
        w.write("leafbot/r1/camera/depth", encode(broken), T0)
        w.write("leafbot/r1/camera/depth", encode(good), T0 + MS)
    counts = export(src, tmp_path / "fox.mcap", max_points=5000)
    assert counts["/r1/camera/points"] == 1  # the good one, after the broken one
    assert "skipped leafbot/r1/camera/depth" in capsys.readouterr().err


def test_sweep_skips_a_broken_frame_and_refuses_a_heat_map_it_could_not_write(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import msgspec

    from leafbot.schemas.types import NDArray
    from leafbot.services.recorder.sweep import sweep_command

    path = tmp_path / "s.mcap"
    broken = msgspec.structs.replace(
        synthetic.leaf_frame(1, T0), depth=NDArray(dtype="uint16", shape=[480, 848], data=b"")
    )
    with SessionWriter(path) as w:
        w.write("leafbot/r1/camera/depth", encode(broken), T0)
        w.write("leafbot/r1/camera/depth", encode(synthetic.leaf_frame(2, T0 + MS)), T0 + MS)
    scores = sweep(path, parse_grid(["eps_m=0.006"]))
    assert scores[0].frames == 1 and "skipped frame 1" in capsys.readouterr().err
    # a heat map it cannot write is said before the sweep runs, not after
    grid = ["eps_m=0.006"]
    assert sweep_command(str(path), grid, heatmap=str(tmp_path / "h.xyz")) == 1
    assert sweep_command(str(path), grid, heatmap=str(tmp_path / "no" / "h.png")) == 1
    err = capsys.readouterr().err
    assert "the heat map is a .png" in err and "no folder" in err


def test_replay_goes_on_past_a_corrupt_chunk_and_warns(tmp_path: Path) -> None:
    from leafbot.services.recorder.reading import Recording

    path = tmp_path / "s.mcap"
    with SessionWriter(path, chunk_size_bytes=32 * 1024) as w:
        for i in range(12):
            t = T0 + i * 100 * MS
            w.write("leafbot/r1/camera/depth", encode(synthetic.leaf_frame(i + 1, t)), t)
    with Recording(path) as rec:
        every = list(rec.messages())
    chunks = sorted({m.offset for m in every})
    assert len(chunks) >= 3
    bad = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    data[bad + 60 : bad + 80] = b"\x00" * 20
    path.write_bytes(bytes(data))
    sent: list[str] = []
    stats = replay(path, lambda k, b: sent.append(k), ReplayOptions(rate=float("inf")))
    assert len(sent) == stats.messages == sum(1 for m in every if m.offset != bad)
    assert any(w.startswith("warning: skipped") and str(bad) in w for w in stats.warnings)


def test_diff_of_a_damaged_recording_says_what_it_could_not_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from leafbot.services.recorder.diff import diff_command

    a = arm_file(tmp_path / "a.mcap")
    b = tmp_path / "b.mcap"
    with SessionWriter(b) as w:  # the same arm states, one of them undecodable
        for i in range(10):
            t = T0 + i * 100 * MS
            data = encode(synthetic.arm_state(i + 1, t))
            w.write("leafbot/r1/arm/state", data[:5] if i == 4 else data, t)
    assert diff_command(str(a), str(b), ["**/arm/*"]) == 1  # (it ended with exit 2 before)
    out, err = capsys.readouterr()
    assert "1 message(s) on leafbot/r1/arm/state do not decode" in err
    assert "the recordings differ" in out
