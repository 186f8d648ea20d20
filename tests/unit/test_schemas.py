"""Messages: round trips, plain-msgpack readability, precise decode errors, fresh JSON Schemas."""

from __future__ import annotations

import contextlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from leafbot import schemas
from leafbot.schemas import (
    ALL_MESSAGES,
    DecodeError,
    Header,
    Intrinsics,
    NDArray,
    Pose,
    decode,
    decode_any,
    encode,
    keys,
)
from leafbot.schemas import messages as m
from leafbot.schemas.jsonschema_gen import stale

H = Header(stamp_ns=1_700_000_000_000_000_000, seq=7, frame_id="base", source="test")
P = Pose(position=(0.1, -0.2, 0.3), orientation=(0.0, 0.0, 0.0, 1.0))


def sample_messages() -> list[m.Message]:
    depth = np.arange(12, dtype=np.uint16).reshape(3, 4)
    cand = m.LeafCandidate(
        candidate_id=3,
        pose_camera=P,
        pose_base=P,
        size_m=(0.09, 0.05, 0.003),
        stem_camera=(0.0, 0.0, 0.25),
        stem_base=None,
        points=812,
        score=0.9,
    )
    attempt = m.AttemptRecord(attempt=1, candidate_id=3, viable=True, actuation_s=4.2)
    truth = m.LeafTruth(
        leaf_id=1,
        centre_m=(0, 0, 0),
        normal=(0, 0, 1),
        axis=(1, 0, 0),
        length_m=0.09,
        width_m=0.05,
        petiole_base_m=(0, 0, 0),
        blade_start_m=(0, 0, 0),
        visible_fraction=0.5,
    )
    return [
        m.DepthFrame(
            header=H,
            depth=NDArray.from_numpy(depth),
            intrinsics=Intrinsics(fx=425, fy=425, cx=423, cy=240, width=4, height=3),
            camera_pose=P,
            scene="3",
        ),
        m.LeafCandidates(
            header=H,
            frame_seq=1,
            frame_stamp_ns=5,
            camera_pose=P,
            method="paper",
            candidates=[cand],
            timing_ms={"total": 12.5},
        ),
        m.ArmState(
            header=H,
            joints_rad=[0.0] * 6,
            tool_pose=P,
            moving=True,
            command_id="c1",
            phase="executing",
        ),
        m.ArmCommand(header=H, command_id="c2", kind="move_linear", pose=P),
        m.ArmReply(
            header=H,
            command_id="c2",
            accepted=False,
            reason="unreachable",
            detail={"candidate": False},
        ),
        m.CutterStatus(
            header=H,
            state="ARMED",
            armed=True,
            switch_armed=True,
            gate_pulse_us=2000,
            gates_closed=False,
            cut_count=2,
        ),
        m.CutterCommand(header=H, command_id="c3", kind="cut"),
        m.CutterReply(header=H, command_id="c3", accepted=True),
        m.OrchestratorState(header=H, state="CUT", trial=1, attempt=2, target_id=3),
        m.TrialEvent(
            header=H,
            trial=1,
            attempt=2,
            event="severed",
            from_state="CUT",
            to_state="RETREAT",
            reason="gates closed",
            data={"target_id": 3},
        ),
        m.TrialSummary(
            header=H, trial=1, counts={"potential": 4}, attempts=[attempt], perception_s=0.4
        ),
        m.OrchestratorCommand(header=H, command_id="c4", kind="start", trial=1),
        m.OrchestratorReply(header=H, command_id="c4", accepted=True),
        m.WorldTruth(header=H, scene_seed=3, crop="avocado", leaves=[truth], removed_ids=[2]),
        m.CutOutcome(
            header=H,
            scene_seed=3,
            cut_index=1,
            target_id=1,
            category="clean",
            captured_ids=[1],
            severed_ids=[1],
            collateral_ids=[],
            collision=False,
            cut_distance_from_stem_m=-0.006,
            cutter_pose=P,
        ),
        m.RetreatOutcome(
            header=H, scene_seed=3, cut_index=1, collision=True, collision_branch_ids=[4]
        ),
        m.WorldCommand(header=H, command_id="c5", kind="reset", scene_seed=4),
        m.WorldReply(header=H, command_id="c5", accepted=True),
    ]


def test_every_message_type_has_a_sample() -> None:
    assert {type(x) for x in sample_messages()} == set(ALL_MESSAGES)


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda x: type(x).__name__)
def test_round_trip(msg: m.Message) -> None:
    data = encode(msg)
    assert decode(data, type(msg)) == msg
    assert decode_any(data) == msg


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda x: type(x).__name__)
def test_plain_msgpack_reads_every_message(msg: m.Message) -> None:
    plain = msgpack.unpackb(encode(msg), raw=False)
    assert plain["type"] == type(msg).__name__
    assert plain["schema_version"] == 1
    assert plain["header"]["seq"] == 7
    assert plain["header"]["source"] == "test"


def test_plain_msgpack_reads_a_depth_array() -> None:
    depth = np.array([[0, 500], [65535, 1234]], dtype=np.uint16)
    msg = sample_messages()[0]
    msg = type(msg)(
        **{
            **{f: getattr(msg, f) for f in msg.__struct_fields__},
            "depth": NDArray.from_numpy(depth),
        }
    )
    plain = msgpack.unpackb(encode(msg), raw=False)["depth"]
    back = np.frombuffer(plain["data"], dtype="<" + np.dtype(plain["dtype"]).str[1:])
    np.testing.assert_array_equal(back.reshape(plain["shape"]), depth)


def test_ndarray_rejects_inconsistent_bytes() -> None:
    arr = NDArray(dtype="uint16", shape=[2, 2], data=b"\x00" * 7)
    with pytest.raises(ValueError, match="7 bytes"):
        arr.to_numpy()
    with pytest.raises(schemas.EncodeError):
        NDArray.from_numpy(np.zeros(2, dtype=np.complex64))


def test_a_mask_packs_eight_pixels_a_byte_and_unpacks_only_to_its_shape() -> None:
    mask = np.random.default_rng(0).random((5, 13)) < 0.5
    packed = NDArray.from_mask(mask)
    assert packed.dtype == "uint8" and packed.shape == [5, 2]
    np.testing.assert_array_equal(packed.to_mask((5, 13)), mask)
    with pytest.raises(ValueError, match="not a"):
        packed.to_mask((5, 17))
    with pytest.raises(schemas.EncodeError):
        NDArray.from_mask(np.zeros(4, bool))


def test_garbage_is_a_decode_error_naming_the_type() -> None:
    with pytest.raises(DecodeError, match="CutterCommand") as info:
        decode(b"\xc1\xff garbage", m.CutterCommand, key="leafbot/r1/cutter/cmd")
    assert info.value.type_name == "CutterCommand"
    assert "leafbot/r1/cutter/cmd" in str(info.value)


def test_truncated_bytes_are_a_decode_error() -> None:
    data = encode(sample_messages()[0])
    with pytest.raises(DecodeError, match="DepthFrame"):
        decode(data[: len(data) // 2], m.DepthFrame)


def test_another_type_is_a_decode_error() -> None:
    data = encode(m.CutterCommand(header=H, command_id="x", kind="cut"))
    with pytest.raises(DecodeError, match=r"CutterReply.*type"):
        decode(data, m.CutterReply)


def test_wrong_field_type_names_the_field() -> None:
    plain = msgpack.unpackb(encode(m.CutterCommand(header=H, command_id="x", kind="cut")))
    plain["kind"] = "fire"
    with pytest.raises(DecodeError, match=r"kind"):
        decode(msgpack.packb(plain), m.CutterCommand)


def test_newer_schema_version_is_refused() -> None:
    plain = msgpack.unpackb(encode(m.CutterCommand(header=H, command_id="x", kind="cut")))
    plain["schema_version"] = 99
    with pytest.raises(DecodeError, match="schema_version 99 is newer"):
        decode(msgpack.packb(plain), m.CutterCommand)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_raise_anything_else(data: bytes) -> None:
    for t in (m.ArmCommand, m.CutterCommand, m.DepthFrame):
        with contextlib.suppress(DecodeError):
            decode(data, t)
    with contextlib.suppress(DecodeError):
        decode_any(data)


def test_json_schemas_are_current() -> None:
    assert stale() == [], "run `make schemas` to regenerate schemas/jsonschema/"


def test_keys() -> None:
    assert keys.key("r1", keys.ARM_CMD) == "leafbot/r1/arm/cmd"
    assert keys.alive_key("r2", "arm") == "leafbot/r2/alive/arm"
    assert keys.type_for_key("leafbot/r1/camera/depth") is m.DepthFrame
    assert keys.type_for_key("other/r1/camera/depth") is None
    with pytest.raises(ValueError, match="robot id"):
        keys.key("a/b", keys.ARM_CMD)
