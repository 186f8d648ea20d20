"""The demo's conductor: which view a trial's picture is drawn from."""

from __future__ import annotations

from types import SimpleNamespace

from leafbot.demo import Conductor
from leafbot.schemas import Header, TrialEvent


class _Bus:  # what Conductor subscribes with, and nothing more
    def watch_alive(self, callback) -> None: ...
    def subscribe(self, key, kind, callback) -> None: ...


def _frame(seq: int) -> SimpleNamespace:
    return SimpleNamespace(header=SimpleNamespace(seq=seq), scene="11")


def _perceived(frame_seq: int) -> TrialEvent:
    return TrialEvent(
        header=Header(stamp_ns=0, seq=1, frame_id="base", source="orchestrator"),
        trial=1,
        attempt=0,
        event="perceived",
        from_state="PERCEIVE",
        to_state="SELECT",
        data={"target_id": None, "frame_seq": frame_seq},
    )


def test_the_trial_picture_is_the_view_the_robot_chose_its_leaves_from() -> None:
    """Perception answers frames before the orchestrator asks for a fresh one (taken once
    the arm is home): the picture is the frame its PERCEIVE -> SELECT names, not the first
    one answered after the start, and a later view (after a resume) does not replace it."""
    c = Conductor(_Bus())  # type: ignore[arg-type]
    c._trial_active, c._scene = True, "11"
    answers = {seq: SimpleNamespace(frame_seq=seq, candidates=[seq]) for seq in (12, 14, 16)}
    for seq in (12, 14, 16):
        c._on_frame(_frame(seq))  # type: ignore[arg-type]
        c._on_candidates(answers[seq])  # type: ignore[arg-type]
    assert c.first_view is not None and c.first_view[1] is answers[12]  # (until it is named)
    c._on_event(_perceived(16))
    assert c.first_view[0].header.seq == 16 and c.first_view[1] is answers[16]
    c._on_event(_perceived(14))  # a later perception of the same trial
    assert c.first_view[1] is answers[16]
    assert c.events.qsize() == 2  # every transition still reaches the demo's printer
