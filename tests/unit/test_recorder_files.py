"""Recording files: what the writer puts in MCAP, reading back, damage, recovery, inspection."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader

from leafbot.cli import main as leafbot_main
from leafbot.schemas import CutterStatus, encode
from leafbot.services.recorder import synthetic
from leafbot.services.recorder.cat import cat_command, iter_json
from leafbot.services.recorder.errors import (
    MessageError,
    OutputExists,
    RecordingError,
    TruncatedRecording,
)
from leafbot.services.recorder.inspect import info
from leafbot.services.recorder.reading import KeyFilter, Recording, parse_time
from leafbot.services.recorder.recover import recover
from leafbot.services.recorder.writer import SessionWriter

T0 = 1_700_000_000_000_000_000
DEPTH = "leafbot/r1/camera/depth"
ARM = "leafbot/r1/arm/state"
TRUTH = "leafbot/r1/world/truth"


def write_session(path: Path, frames: int = 6, chunk: int = 64 * 1024, **kw) -> Path:
    """`frames` depth frames at 10 Hz with arm states at 20 Hz and one truth."""
    with SessionWriter(path, chunk_size_bytes=chunk, **kw) as w:
        w.write(TRUTH, encode(synthetic.leaf_truth(1, T0)), T0 + 1)
        for i in range(frames):
            t = T0 + i * 100_000_000
            w.write(DEPTH, encode(synthetic.leaf_frame(i + 1, t)), t + 5_000_000)
            for j in range(2):
                ta = t + j * 50_000_000
                w.write(ARM, encode(synthetic.arm_state(2 * i + j + 1, ta)), ta + 1_000_000)
    return path


def corrupt_chunk(path: Path, offset: int, out: Path) -> bytes:
    """A copy of `path` at `out` with 20 bytes zeroed inside the chunk at `offset` (in its
    compressed bytes, past the 9-byte record head and its fields); the damaged bytes."""
    data = bytearray(path.read_bytes())
    data[offset + 60 : offset + 80] = b"\x00" * 20
    out.write_bytes(bytes(data))
    return bytes(data)


def test_writer_records_one_channel_per_key_with_msgpack_and_json_schema(tmp_path: Path) -> None:
    path = write_session(tmp_path / "s.mcap", config={"robot": "r1"})
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {DEPTH, ARM, TRUTH}
        for ch in topics.values():
            assert ch.message_encoding == "msgpack"
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            json.loads(schema.data)
        assert summary.schemas[topics[DEPTH].schema_id].name == "DepthFrame"
        assert (
            summary.chunk_indexes and summary.chunk_indexes[0].compression == "lz4"
        )  # the default
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["leafbot"]["robot"] == "r1" and "git_commit" in meta["leafbot"]
        assert json.loads(meta["leafbot"]["config"]) == {"robot": "r1"}
        msgs = list(reader.iter_messages(topics=[DEPTH]))
    assert len(msgs) == 6
    _, _, first = msgs[0]
    assert first.publish_time == T0  # the header stamp
    assert first.log_time == T0 + 5_000_000  # the receive time
    assert msgpack.unpackb(first.data)["type"] == "DepthFrame"


@pytest.mark.parametrize("compression", ["lz4", "zstd", "none"])
def test_every_compression_reads_back_the_same_messages(tmp_path: Path, compression: str) -> None:
    path = write_session(tmp_path / f"{compression}.mcap", compression=compression)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert {c.compression for c in summary.chunk_indexes} == {
            "" if compression == "none" else compression
        }
        theirs = [(ch.topic, m.log_time, m.data) for _, ch, m in reader.iter_messages()]
    with Recording(path) as rec:
        ours = [(r.key, r.log_time_ns, r.data) for r in rec.messages()]
    assert sorted(ours) == sorted(theirs) and len(ours) == 6 + 12 + 1


def test_writer_never_overwrites(tmp_path: Path) -> None:
    path = write_session(tmp_path / "s.mcap")
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        SessionWriter(path)
    assert path.read_bytes() == before


def test_split_by_size_and_by_duration_makes_complete_parts(tmp_path: Path) -> None:
    by_size = tmp_path / "size" / "s.mcap"
    with SessionWriter(by_size, chunk_size_bytes=32 * 1024, split_size_bytes=40_000) as w:
        for i in range(8):
            t = T0 + i * 100_000_000
            w.write(DEPTH, encode(synthetic.leaf_frame(i + 1, t, noise_mm=2.0)), t)
    assert len(w.paths) > 1 and w.paths[0] == by_size
    assert w.paths[1].name == "s_001.mcap"
    counts = [info(p)["messages"] for p in w.paths]
    assert sum(counts) == 8 and all(c > 0 for c in counts)
    for p in w.paths:
        assert info(p)["complete"] and info(p)["metadata"]["leafbot"][0]["part"]

    by_time = tmp_path / "time" / "s.mcap"
    with SessionWriter(by_time, split_duration_s=0.25) as w:
        for i in range(10):
            t = T0 + i * 100_000_000
            w.write(ARM, encode(synthetic.arm_state(i + 1, t)), t)
    assert [info(p)["messages"] for p in w.paths] == [3, 3, 3, 1]


def test_info_json_shape(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_session(tmp_path / "s.mcap")
    assert leafbot_main(["mcap", "info", str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    ch = {c["topic"]: c for c in data["channels"]}
    assert ch[DEPTH]["messages"] == 6 and ch[DEPTH]["schema"] == "DepthFrame"
    assert ch[ARM]["messages"] == 12
    assert data["complete"] is True and data["messages"] == 19
    assert data["duration_s"] == pytest.approx(0.55, abs=0.01)
    assert ch[ARM]["rate_hz"] > 0 and data["size_bytes"] == path.stat().st_size


def test_truncated_file_reads_to_its_last_complete_chunk_and_recovers(tmp_path: Path) -> None:
    full = write_session(tmp_path / "full.mcap", frames=12, chunk=32 * 1024)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])

    with Recording(cut) as rec:
        got = list(rec.messages())
        assert isinstance(rec.damage, TruncatedRecording)
        assert 0 < rec.damage.offset < len(data) // 2
        assert not rec.finished
    assert 0 < len(got) < 25
    summary = info(cut)
    assert summary["complete"] is False and summary["damage"]["offset"] == rec.damage.offset

    result = recover(cut)
    assert result.out == tmp_path / "cut.recovered.mcap" and result.messages == len(got)
    with result.out.open("rb") as f:  # the official reader accepts it, with a summary
        reader = make_reader(f)
        assert reader.get_summary() is not None
        n = sum(1 for _ in reader.iter_messages())
        assert n == len(got)
        assert any(m.name == "leafbot" for m in reader.iter_metadata())
    assert cut.read_bytes() == data[: len(data) // 2]  # the input is untouched
    with pytest.raises(OutputExists):
        recover(cut)


def test_a_corrupt_chunk_names_its_offset_and_recover_skips_it(tmp_path: Path) -> None:
    path = write_session(tmp_path / "s.mcap", frames=10, chunk=32 * 1024)
    with Recording(path) as rec:
        offsets = sorted({o for o, _ in rec.records() if o > 8})
    bad = offsets[len(offsets) // 2]
    path2 = tmp_path / "bad.mcap"
    corrupt_chunk(path, bad, path2)
    with Recording(path2) as rec, pytest.raises(RecordingError) as err:
        list(rec.messages())
    assert err.value.offset == bad and str(path2) in str(err.value)
    result = recover(path2, tmp_path / "fixed.mcap")
    assert len(result.skipped) == 1 and result.skipped[0].offset == bad
    assert 0 < result.messages < 31  # 1 truth + 10 frames + 20 arm states


@pytest.mark.parametrize(
    ("content", "needle"),
    [(b"", "empty file"), (b"PK\x03\x04 not mcap at all", "not an MCAP file")],
)
def test_non_mcap_files_give_a_clear_error(tmp_path: Path, content: bytes, needle: str) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    with pytest.raises(RecordingError) as err:
        info(path)
    assert needle in str(err.value) and str(path) in str(err.value) and err.value.offset == 0
    assert leafbot_main(["mcap", "cat", str(path)]) == 1
    with pytest.raises(RecordingError, match="no such file"):
        info(tmp_path / "missing.mcap")
    with pytest.raises(RecordingError, match="a folder, not a recording"):
        info(tmp_path)


def test_cat_decodes_msgpack_as_json_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_session(tmp_path / "s.mcap")
    assert leafbot_main(["mcap", "cat", str(path), "--keys", "**/camera/**", "--json"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(lines) == 6 and {x["key"] for x in lines} == {DEPTH}
    frame = lines[0]["message"]
    assert frame["type"] == "DepthFrame" and frame["depth"]["shape"] == [480, 848]
    assert frame["depth"]["data"] == {"bytes": 480 * 848 * 2}
    assert lines[0]["publish_time_ns"] == T0
    rows = list(iter_json(path, exclude=["**/camera/**"], start="0.2", end="0.3"))
    assert rows and all(0.2e9 <= r["log_time_ns"] - (T0 + 1) <= 0.3e9 for r in rows)
    assert {r["key"] for r in rows} <= {ARM, TRUTH}


def test_unknown_types_and_newer_schemas_name_the_channel(tmp_path: Path) -> None:
    path = tmp_path / "odd.mcap"
    status = synthetic.arm_state(1, T0)
    newer = msgpack.unpackb(encode(status))
    newer["schema_version"] = 99
    with SessionWriter(path) as w:
        w.write("leafbot/r1/arm/state", msgpack.packb(newer), T0)
        w.write("leafbot/r1/mystery", msgpack.packb({"type": "Mystery", "x": 1}), T0 + 1)
        w.write("leafbot/r1/garbage", b"\xc1\xc1\xc1", T0 + 2)
        w.write("leafbot/r1/cutter/status", encode(_status()), T0 + 3)
    errors: list = []
    rows = list(iter_json(path, errors=errors))
    assert [r["key"] for r in rows] == ["leafbot/r1/cutter/status"]
    by_channel = {e.channel: str(e) for e in errors}
    assert all(isinstance(e, MessageError) for e in errors)
    assert "newer" in by_channel["leafbot/r1/arm/state"]
    assert "unknown message type" in by_channel["leafbot/r1/mystery"]
    assert "leafbot/r1/garbage" in by_channel
    assert all(str(path) in s for s in by_channel.values())
    assert cat_command(str(path), None) == 1  # reported, after printing what decodes


def _status() -> CutterStatus:
    return CutterStatus(
        header=synthetic.header(1, T0, "cutter"),
        state="SAFE",
        armed=False,
        switch_armed=True,
        gate_pulse_us=1500,
        gates_closed=False,
        cut_count=0,
    )


def test_key_filter_and_time_parsing() -> None:
    f = KeyFilter(["**/camera/**", "leafbot/r1/arm/*"], ["**/arm/cmd"])
    assert f(DEPTH) and f(ARM) and not f("leafbot/r1/arm/cmd") and not f(TRUTH)
    assert KeyFilter()(TRUTH)
    assert parse_time("1.5", 10) == 10 + 1_500_000_000
    assert parse_time(str(T0), 10) == T0


def test_record_head_is_what_the_reader_checks(tmp_path: Path) -> None:
    """A file whose first record claims more bytes than exist is truncated at offset 8."""
    path = tmp_path / "t.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + struct.pack("<BQ", 1, 10_000) + b"abc")
    with Recording(path) as rec:
        assert list(rec.messages()) == []
        assert rec.damage is not None and rec.damage.offset == 8


def test_recover_keeps_the_messages_of_a_channel_whose_record_was_in_a_corrupt_chunk(
    tmp_path: Path,
) -> None:
    """The summary of a finished file names every channel: a chunk lost to corruption takes
    its own messages, not those of its channels in the chunks after it."""
    path = write_session(tmp_path / "s.mcap", frames=10, chunk=32 * 1024)
    with Recording(path) as rec:
        # the first chunk: where each channel's record was written (the file's metadata
        # record comes before it)
        first = min(o for o, r in rec.records() if type(r).__name__ == "Channel")
        every = list(rec.messages())
        later = {m.key for m in every if m.offset != first}  # in the chunks after it
    bad = tmp_path / "bad.mcap"
    corrupt_chunk(path, first, bad)
    result = recover(bad, tmp_path / "fixed.mcap")
    assert [e.offset for e in result.skipped] == [first]
    assert result.orphans == 0  # before: every later message of those channels dropped
    with Recording(tmp_path / "fixed.mcap") as fixed:
        topics = {m.key for m in fixed.messages()}
    assert topics == later and result.messages == sum(1 for m in every if m.offset != first)


def test_cat_goes_on_past_a_corrupt_chunk_and_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_session(tmp_path / "s.mcap", frames=10, chunk=32 * 1024)
    with Recording(path) as rec:
        offsets = sorted({o for o, _ in rec.records() if o > 8})
        every = list(rec.messages())
    bad = offsets[len(offsets) // 2]
    damaged = tmp_path / "bad.mcap"
    corrupt_chunk(path, bad, damaged)
    assert cat_command(str(damaged), None, as_json=True) == 1
    out, err = capsys.readouterr()
    lines = out.splitlines()
    after = [m for m in every if m.offset > bad]
    assert after and len(lines) == sum(1 for m in every if m.offset != bad)
    assert f"at byte {bad}: a chunk that does not decompress" in err  # passed over, named


def test_cat_past_the_corrupt_chunk_that_held_the_channel_records(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The mcap writer puts a channel's record in the chunk of its first message: that
    chunk lost, the summary (intact) still names the channel, and the later messages come."""
    path = write_session(tmp_path / "s.mcap", frames=10, chunk=32 * 1024)
    with Recording(path) as rec:
        first = min(o for o, r in rec.records() if type(r).__name__ == "Channel")
        every = list(rec.messages())
    damaged = tmp_path / "bad.mcap"
    data = corrupt_chunk(path, first, damaged)
    assert cat_command(str(damaged), None, as_json=True) == 1
    out, err = capsys.readouterr()
    assert len(out.splitlines()) == sum(1 for m in every if m.offset != first)
    assert f"at byte {first}: a chunk that does not decompress" in err

    # without a summary (the file cut short after the data): the orphans are said
    summary_start = int.from_bytes(data[-28:-20], "little")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bytes(data[:summary_start]))
    assert cat_command(str(cut), None, as_json=True) == 1
    err = capsys.readouterr().err
    assert "whose channel record was lost (passed over)" in err
