"""The orchestrator's pure parts: the declared machine, the retrieval geometry, the queue, stats."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from statemachine.exceptions import TransitionNotAllowed

from leafbot.schemas import LeafCandidate, Pose
from leafbot.services.orchestrator import stats
from leafbot.services.orchestrator.machine import ACTIVE, RetrievalMachine
from leafbot.services.orchestrator.retrieval import (
    CandidateQueue,
    outline_ok,
    plan_retrieval,
    size_ok,
)


class Model:
    has_target = True
    target_viable = True
    enough_cut = False


def leaf(
    cid: int,
    pos: tuple[float, float, float],
    score: float = 0.9,
    length: float = 0.09,
    stem: tuple[float, float, float] | None = None,
    quat=(0.0, 0.0, 0.0, 1.0),
) -> LeafCandidate:
    pose = Pose(position=pos, orientation=quat)
    return LeafCandidate(
        candidate_id=cid,
        pose_camera=pose,
        pose_base=pose,
        size_m=(length, 0.05, 0.003),
        stem_base=stem,
        points=500,
        score=score,
    )


def test_a_full_retrieval_walks_the_paper_sequence() -> None:
    m = RetrievalMachine(model=Model())
    seen = [m.state_name]
    for event in (
        "start",
        "homed",
        "perceived",
        "selected",
        "checked",
        "at_offset",
        "at_leaf",
        "severed",
        "retreated",
    ):
        m.send(event)
        seen.append(m.state_name)
    assert seen == [
        "IDLE",
        "HOME",
        "PERCEIVE",
        "SELECT",
        "CHECK",
        "OFFSET",
        "APPROACH",
        "CUT",
        "RETREAT",
        "VERIFY",
    ]
    m.send("verified")  # not the trial's last leaf: the next one
    assert m.state_name == "SELECT"


def test_guards_decide_the_branches() -> None:
    model = Model()
    m = RetrievalMachine(model=model)
    for e in ("start", "homed", "perceived"):
        m.send(e)
    model.has_target = False
    m.send("selected")
    assert m.state_name == "DONE"
    # verified with the trial's leaves in: done
    model = Model()  # (the machine keeps its state on its model)
    m = RetrievalMachine(model=model, start_value="verify")
    model.enough_cut = True
    m.send("verified")
    assert m.state_name == "DONE"


def test_fault_pause_and_estop_from_every_active_state() -> None:
    for state in ACTIVE:
        for event, expected in (
            ("fail", "FAULT"),
            ("pause", "PAUSED"),
            ("emergency_stop", "E-STOP"),
        ):
            m = RetrievalMachine(model=Model(), start_value=state)
            m.send(event)
            assert m.state_name == expected, (state, event)


def test_illegal_events_are_refused() -> None:
    m = RetrievalMachine(model=Model())
    with pytest.raises(TransitionNotAllowed):
        m.send("severed")
    assert m.state_name == "IDLE"


def test_cut_pose_puts_the_blade_across_the_petiole() -> None:
    # a leaf whose midrib (x) points along +z of the base, normal (z) along -x
    rot = Rotation.from_matrix(np.column_stack([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]))
    stem = (0.5, 0.0, 0.30)
    c = leaf(1, (0.5, 0.0, 0.345), stem=stem, quat=tuple(rot.as_quat()))
    plan = plan_retrieval(c, petiole_margin_m=0.008, offset_beyond_tip_m=0.0)
    r_cut = Rotation.from_quat(plan.cut_pose.quat_array()).as_matrix()
    np.testing.assert_allclose(r_cut[:, 2], [0, 0, -1], atol=1e-9)  # approach tip -> stem
    np.testing.assert_allclose(plan.cut_pose.position_array(), [0.5, 0.0, 0.292], atol=1e-9)
    # offset: one leaf length from the centre, back along the approach (above the tip)
    np.testing.assert_allclose(plan.offset_pose.position_array(), [0.5, 0.0, 0.435], atol=1e-9)
    assert not plan.stem_estimated
    assert np.linalg.det(r_cut) == pytest.approx(1.0)
    # or the chamber's opening a set distance beyond the tip (length 0.09 by default)
    near = plan_retrieval(c, petiole_margin_m=0.008, offset_beyond_tip_m=0.015)
    np.testing.assert_allclose(near.offset_pose.position_array(), [0.5, 0.0, 0.405], atol=1e-9)
    assert near.cut_pose == plan.cut_pose
    # and the queue plans with the distance it was given
    q = CandidateQueue(offset_beyond_tip_m=0.03)
    q.refresh([c])
    np.testing.assert_allclose(q.targets[0].plan.offset_pose.position_array(), [0.5, 0.0, 0.42],
                               atol=1e-9)  # fmt: skip


def test_stem_is_estimated_when_perception_gives_none() -> None:
    plan = plan_retrieval(leaf(1, (0.5, 0.0, 0.3), length=0.1))
    assert plan.stem_estimated
    np.testing.assert_allclose(plan.stem_m, [0.45, 0.0, 0.3])


def test_queue_keeps_labels_across_refreshes_and_drops_vanished_leaves() -> None:
    q = CandidateQueue(match_tolerance_m=0.02)
    q.refresh([leaf(1, (0.5, 0, 0.3), score=0.5), leaf(2, (0.6, 0, 0.3), score=0.9)])
    assert len(q) == 2
    q.targets[1].label, q.targets[1].checked = "viable", True
    q.targets[0].label, q.targets[0].checked = "potential", True  # checked, not viable
    first = q.next(np.zeros(3))
    assert first is not None and first.candidate.candidate_id == 2
    # the leaf moved 5 mm and got a new id: same target, label kept; leaf 1 vanished
    q.refresh([leaf(7, (0.605, 0, 0.3))])
    assert len(q.targets) == 1 and q.targets[0].label == "viable" and q.targets[0].tried
    assert q.still_there(leaf(2, (0.6, 0, 0.3)))
    assert not q.still_there(leaf(2, (0.6, 0, 0.3), length=0.2))  # a neighbour, not it
    assert q.next(np.zeros(3)) is None
    assert q.counts() == {"potential": 2, "candidate": 1, "viable": 1}


def test_a_refresh_keeps_the_checked_approach_only_while_the_leaf_looks_the_same() -> None:
    from dataclasses import replace

    q = CandidateQueue(match_tolerance_m=0.02)
    q.refresh([leaf(1, (0.5, 0, 0.3)), leaf(2, (0.7, 0, 0.3))])
    for t in q.targets:  # the arm's check searched another approach and validated it
        t.planned_from = t.plan
        t.plan = replace(t.plan, cut_pose=Pose(position=(9.0, 9.0, 9.0)))
        t.label, t.checked, t.offset_joints_rad = "viable", True, (0.1,) * 6
    # leaf 1 seen 3 mm away: the same retrieval, the checked plan and its joints stay;
    # leaf 2's midrib now points 90 deg away: the stem moved, so it must be checked again
    turned = Rotation.from_euler("z", 90, degrees=True).as_quat()
    q.refresh([leaf(5, (0.503, 0, 0.3)), leaf(6, (0.7, 0, 0.3), quat=turned)])
    same, moved = q.targets
    assert same.checked and same.label == "viable" and same.offset_joints_rad == (0.1,) * 6
    assert same.plan.cut_pose.position == (9.0, 9.0, 9.0)
    assert not moved.checked and moved.label == "potential" and moved.offset_joints_rad is None
    assert moved.plan == plan_retrieval(moved.candidate, q.petiole_margin_m)
    # an unchecked leaf can still be chosen (it is checked when it comes up)
    assert q.next(np.zeros(3)) is not None


def test_size_filter() -> None:
    assert size_ok(leaf(1, (0, 0, 0), length=0.09), 0.04, 0.175)[0]
    ok, why = size_ok(leaf(1, (0, 0, 0), length=0.2), 0.04, 0.175)
    assert not ok and "chamber" in why


def test_stats_describe_and_rates() -> None:
    d = stats.describe([1.0, 2.0, 3.0, 10.0])
    assert d["median"] == 2.5 and d["min"] == 1.0 and d["max"] == 10.0 and d["n"] == 4
    assert stats.describe([])["mean"] is None
    r = stats.rates({"viable": 39, "captured": 27, "cut": 21, "clean": 4})
    assert r["captured_of_viable"] == pytest.approx(0.692, abs=1e-3)
    assert r["clean_of_cut"] == pytest.approx(0.190, abs=1e-3)
    text = stats.format_tables(stats.PAPER_COUNTS, {"perception": d}, trials=46)
    assert "69.2 %" in text and "captured" in text


def test_counts_are_the_first_view_plus_what_was_attempted() -> None:
    q = CandidateQueue(match_tolerance_m=0.02)
    q.refresh([leaf(1, (0.5, 0, 0.3))])
    q.refresh([leaf(1, (0.5, 0, 0.3)), leaf(2, (0.7, 0, 0.3)), leaf(3, (0.9, 0, 0.3))])
    assert q.counts()["potential"] == 1  # later views do not add leaves by themselves
    for t in q.targets:
        t.checked, t.label = True, "viable"
    q.targets[0].tried = True
    picked = q.next(np.zeros(3))
    assert picked is not None
    # selected only (the check may yet find it not viable): not counted
    assert q.counts() == {"potential": 1, "candidate": 1, "viable": 1}
    q.attempting(picked)  # the robot goes for it: it counts
    assert q.counts() == {"potential": 2, "candidate": 2, "viable": 2}
    q.attempting(picked)
    assert q.counts()["potential"] == 2


def test_two_leaves_of_one_view_stay_two_however_close() -> None:
    q = CandidateQueue(match_tolerance_m=0.02)
    q.refresh([leaf(1, (0.5, 0, 0.3)), leaf(2, (0.515, 0, 0.3))])  # 15 mm apart
    assert [t.candidate.candidate_id for t in q.targets] == [1, 2]
    assert q.counts()["potential"] == 2
    a, b = q.targets
    # the next view sees them again, each a little moved and in the other order: each
    # keeps its own target (the nearest pairs first), and nothing is new
    q.refresh([leaf(8, (0.517, 0, 0.3)), leaf(9, (0.502, 0, 0.3))])
    assert q.targets == [b, a] and len(q.seen) == 2
    # one leaf where two were: it is the nearer one; the other vanished from the view
    q.refresh([leaf(10, (0.514, 0, 0.3))])
    assert q.targets == [b] and len(q.seen) == 2


def test_ranking_prefers_leaves_that_look_whole_then_clear_and_quick_then_the_nearest() -> None:
    from leafbot.services.orchestrator.retrieval import Target, rank_key

    home = np.array([0.0, 0.0, 0.0])

    def target(cid: int, x: float, length: float, score: float = 1.0) -> Target:
        c = leaf(cid, (x, 0.0, 0.0), score=score, length=length)
        return Target(candidate=c, plan=plan_retrieval(c))

    ts = [
        target(1, 0.30, 0.055),  # near, but most likely part of a leaf
        target(2, 0.50, 0.095),  # far and whole
        target(3, 0.40, 0.110),  # nearer and whole
        target(4, 0.20, 0.100, score=0.4),  # whole but unsure
    ]
    order = [t.candidate.candidate_id for t in sorted(ts, key=lambda t: rank_key(t, home))]
    assert order == [3, 2, 1, 4]
    # checked by the arm: within a confidence step, the clearer path, then the quicker one
    for t, in_path, reach_s in ((ts[1], 0, 2.0), (ts[2], 3, 1.0)):
        t.checked, t.detail = True, {"cloud_points_in_path": in_path, "approach_s": reach_s}
    order = [t.candidate.candidate_id for t in sorted(ts, key=lambda t: rank_key(t, home))]
    assert order == [2, 3, 1, 4]
    ts[2].detail["cloud_points_in_path"] = 0
    order = [t.candidate.candidate_id for t in sorted(ts, key=lambda t: rank_key(t, home))]
    assert order == [3, 2, 1, 4]


def test_a_leaf_seen_partly_hidden_is_not_viable() -> None:
    import msgspec

    whole = leaf(1, (0, 0, 0))
    assert outline_ok(whole, 0.05) == (True, "")  # not measured: passes
    assert outline_ok(msgspec.structs.replace(whole, hidden_outline=0.05), 0.05)[0]
    ok, why = outline_ok(msgspec.structs.replace(whole, hidden_outline=0.2), 0.05)
    assert not ok and "20.0 %" in why and "partly hidden" in why
    assert outline_ok(msgspec.structs.replace(whole, hidden_outline=0.2), 1.0)[0]


def test_a_leaf_whose_stem_end_perception_is_unsure_of_is_not_viable() -> None:
    import msgspec

    from leafbot.services.orchestrator.retrieval import reason_kind, stem_ok

    sure = msgspec.structs.replace(leaf(1, (0, 0, 0)), stem_confidence=0.95)
    assert stem_ok(sure, 0.9) == (True, "")
    ok, why = stem_ok(msgspec.structs.replace(sure, stem_confidence=0.83), 0.9)
    assert not ok and "0.83" in why and reason_kind(why) == "stem end unsure"
    assert stem_ok(msgspec.structs.replace(sure, stem_confidence=0.5), 0.0)[0]  # off


def test_reasons_for_not_viable_are_counted_by_kind() -> None:
    from leafbot.services.orchestrator.retrieval import reason_kind

    assert reason_kind("leaf 30 mm long is shorter than 40 mm") == "too small"
    assert reason_kind("leaf 200 mm long does not fit the chamber (max 175 mm)") == "too long"
    assert reason_kind("partly hidden: 20 % of its outline ...") == "partly hidden"
    assert reason_kind("the leaf does not fit the chamber 10 mm inside its sides at any of 50") == (
        "does not fit the chamber turned"
    )
    assert reason_kind("collision: the chamber would sweep at least 3 points") == "approach blocked"
    assert reason_kind("the move to the offset pose hits 9 points of the cloud") == (
        "move to the offset pose blocked"
    )
    assert reason_kind("something new") == "other"
    q = CandidateQueue()
    q.refresh([leaf(1, (0, 0, 0)), leaf(2, (0.2, 0, 0)), leaf(3, (0.4, 0, 0))])
    a, b, c = q.targets
    a.checked, a.label, a.reason = True, "candidate", "partly hidden: 20 %"
    b.checked, b.label, b.reason = True, "viable", ""
    c.checked, c.label, c.reason = True, "potential", "leaf 30 mm long is shorter than 40 mm"
    assert q.not_viable() == {"partly hidden": 1, "too small": 1}


def _offline_orchestrator(published: list | None = None, all_alive: bool = False, **ctx_fields):
    """An Orchestrator on a bus that only keeps what it publishes (in `published`), with no
    arm or cutter to make safe; `all_alive`: every required service seen alive."""
    import threading
    from types import SimpleNamespace

    from leafbot import config
    from leafbot.services.orchestrator.service import REQUIRED, Orchestrator

    put = published.append if published is not None else (lambda m: None)

    class Bus:
        def __init__(self) -> None:
            self.renewed: list[str] = []

        def publisher(self, key):
            return SimpleNamespace(put=put, header=lambda f="": None)

        def renew(self, suffix):
            self.renewed.append(suffix)
            return 1

    ctx = SimpleNamespace(
        config=config.load(environ={}), bus=Bus(), stop=threading.Event(), **ctx_fields
    )
    orch = Orchestrator(ctx)
    orch._safe_stop = lambda: None  # no arm or cutter here
    if all_alive:
        for name in REQUIRED:
            orch.on_alive(name, True)
    return orch


@pytest.mark.parametrize("short", [True, False])
def test_the_way_back_is_the_short_line_and_home_only_where_the_check_found_one(short: bool):
    """do_retreat from the cut pose: the line to the check's retreat pose, then home; without
    one, the line back to the offset pose, then home (the paper's way)."""
    from leafbot.schemas import ArmState, Header
    from leafbot.services.orchestrator.retrieval import Target
    from leafbot.services.orchestrator.service import TrialRun

    orch = _offline_orchestrator()
    c = leaf(1, (0.5, 0.0, 0.4), stem=(0.45, 0.0, 0.4))
    plan = plan_retrieval(c)
    back = Pose.from_arrays(plan.cut_pose.position_array() + [0.03, 0, 0], [0, 0, 0, 1])
    target = Target(c, plan, label="viable", checked=True, retreat_pose=back if short else None)
    orch.run = TrialRun(trial=1, queue=CandidateQueue(), target=target, reached_offset=True)
    h = Header(stamp_ns=0, seq=1, frame_id="base", source="t")
    orch.arm_state.set(ArmState(header=h, joints_rad=[0.0] * 6, tool_pose=plan.cut_pose,
                                moving=False))  # fmt: skip
    moves: list[tuple[str, object]] = []

    def move(kind: str, **fields):
        moves.append((kind, fields.get("pose")))
        return True, "", 1.0

    orch.move, orch._disarm, orch.send = move, lambda: None, lambda *a: None
    orch.do_retreat()
    first = back if short else plan.offset_pose
    assert moves == [("move_linear", first), ("home", None)]
    assert orch.run.attempt_phases_s["retreat"] == 2.0


def test_an_estop_during_a_step_is_not_called_an_internal_error():
    """An e-stop that lands while a step waits on a request (a viability check takes
    seconds) leaves the step's own transition no state to go from: that is the e-stop, not
    a bug, and the trial must not end as "internal error"."""
    from leafbot.services.orchestrator.service import Orchestrator, TrialRun

    published: list[object] = []
    orch = _offline_orchestrator(published)
    orch.run = TrialRun(trial=1, queue=CandidateQueue())
    orch.machine.current_state_value = "check"

    def check_with_an_estop_meanwhile(self) -> None:
        self.emergency_stop("e-stop command")  # from the command handler's thread
        self.send("checked", "viable")  # the step goes on as if nothing happened

    orch.ACTIONS = {**Orchestrator.ACTIONS, "check": check_with_an_estop_meanwhile}
    orch._run_until_rest()
    assert orch.machine.state_id == "estop"
    assert "internal error" not in orch.run.ended_because
    assert not any("internal error" in str(getattr(m, "ended_because", "")) for m in published)


@pytest.mark.parametrize("lost_meanwhile", [True, False])
def test_a_request_that_fails_after_a_lost_link_returned_is_still_a_resumable_loss(
    lost_meanwhile: bool,
):
    """A viability check waits up to check_timeout_s (10 s) on its reply. A 5 s outage in
    that wait is seen (the services' tokens go, then come back) while the request is still
    out, and the request fails only after everything is back. The fault is the outage's: it
    names the services that went and resumes, rather than waiting `lost_grace_s` for a loss
    that has already happened and then ending the trial (a CI run's failure). Without a loss
    in the step, the unanswered request stays provisional, as before."""
    from leafbot.services.orchestrator.service import Orchestrator, StepFailed, TrialRun

    published: list[object] = []
    orch = _offline_orchestrator(published, all_alive=True)
    orch.run = TrialRun(trial=1, queue=CandidateQueue())
    orch.machine.current_state_value = "check"

    def check_across_an_outage(self) -> None:
        if lost_meanwhile:  # liveliness, from Zenoh's thread, while the request is out
            for name in ("arm", "camera"):
                self.on_alive(name, False)
            for name in ("arm", "camera"):
                self.on_alive(name, True)
        raise StepFailed("arm check: request failed: Timeout", request_failed=True)

    orch.ACTIONS = {**Orchestrator.ACTIONS, "check": check_across_an_outage}
    orch._run_until_rest()
    assert orch.machine.state_id == "fault"
    assert orch._resumable_fault
    if lost_meanwhile:
        assert "lost arm, camera" in orch.run.ended_because
        assert orch._loss_deadline is None
        orch._all_back_since -= orch.cfg.resume_settle_s  # settled
        assert orch._auto_resume_due()
    else:
        assert "a lost link?" in orch.run.ended_because
        assert orch._loss_deadline is not None and not orch._lost_in_step
        orch._all_back_since -= orch.cfg.resume_settle_s
        assert not orch._auto_resume_due()  # waits to see a service go
        orch._loss_deadline -= orch.cfg.lost_grace_s + 1.0
        before = len(published)
        orch._expire_provisional()
        assert not orch._resumable_fault  # none went: a real failure, the trial ends
        summaries = [m for m in published[before:] if type(m).__name__ == "TrialSummary"]
        assert len(summaries) == 1 and "a lost link?" in summaries[0].ended_because


def test_a_motion_the_arm_stopped_for_want_of_our_states_is_a_request_that_failed():
    """The arm stops the orchestrator's motion once its states stop coming (its heartbeat).
    The orchestrator, seeing that, was cut off from the arm: the step fails as an unanswered
    request does (a fault that resumes if a service is seen gone), not as the arm's own
    failure would."""
    from types import SimpleNamespace

    from leafbot.schemas import ArmReply, ArmState, Header
    from leafbot.services.arm.heartbeat import SILENT
    from leafbot.services.orchestrator.service import StepFailed

    orch = _offline_orchestrator(clock=SimpleNamespace(time_scale=10.0))
    h = Header(stamp_ns=0, seq=1, frame_id="base", source="arm")
    for reason, request_failed in ((f"{SILENT} for 1.0 s: stopped", True), ("stop command", False)):
        orch.arm = lambda kind, **f: ArmReply(
            header=h, command_id="m1", accepted=True, planned_duration_s=1.0
        )
        at = Pose(position=(0.0, 0.0, 0.0))
        state = ArmState(header=h, joints_rad=[0.0] * 6, tool_pose=at, moving=False,
                         command_id="m1", phase="aborted", fault_reason=reason)  # fmt: skip
        orch.arm_state.set(state)
        if request_failed:
            with pytest.raises(StepFailed) as failed:
                orch.move("move_linear", pose=Pose(position=(0.4, 0.0, 0.3)))
            assert failed.value.request_failed and failed.value.link_lost
            assert SILENT in str(failed.value)
        else:  # any other stop: the motion failed, the step decides
            ok, why, _ = orch.move("move_linear", pose=Pose(position=(0.4, 0.0, 0.3)))
            assert not ok and "aborted: stop command" in why


def test_a_resume_command_clears_a_provisional_faults_deadline():
    """A provisional fault (an unanswered request) sets a deadline for a loss to be seen.
    A `resume` out of it, then a lost service in the next step: that fault is a loss, and
    it resumes when the service is back; the old deadline, long past, must not end the
    trial (it did when a resume left it set and no loss fell in the new step's own set)."""
    from leafbot.services.orchestrator.service import LOST, Orchestrator, StepFailed, TrialRun

    orch = _offline_orchestrator(all_alive=True)
    orch.run = TrialRun(trial=1, queue=CandidateQueue())
    orch.machine.current_state_value = "check"

    def unanswered(self) -> None:
        raise StepFailed("arm check: request failed: Timeout", request_failed=True)

    def lost_at_home(self) -> None:  # the arm goes as HOME ends; the next step sees it
        self.on_alive("arm", False)
        self.send("homed", "at home")

    orch.ACTIONS = {**Orchestrator.ACTIONS, "check": unanswered, "home": lost_at_home}
    orch._run_until_rest()
    assert orch.machine.state_id == "fault" and orch._loss_deadline is not None
    orch._loss_deadline -= 100.0  # long past
    orch._begin()  # the `resume` command's way in
    assert orch.machine.state_id == "fault"
    assert f"{LOST}arm" in orch.run.ended_because and orch._resumable_fault
    orch.on_alive("arm", True)
    orch._all_back_since -= orch.cfg.resume_settle_s
    orch._expire_provisional()
    assert orch._resumable_fault, "the old deadline ended a loss's fault"
    assert orch._auto_resume_due()


def _arm_state_now():
    from leafbot.schemas import ArmState, Header

    h = Header(stamp_ns=0, seq=1, frame_id="base", source="arm")
    return ArmState(header=h, joints_rad=[0.0] * 6, tool_pose=Pose(position=(0.0, 0.0, 0.0)),
                    moving=False)  # fmt: skip


@pytest.mark.parametrize("sign", ["quiet", "arm_stopped", "arm_hung"])
def test_a_link_blip_under_the_lease_is_a_lost_links_fault_that_resumes_once_the_arm_is_heard(
    sign: str,
):
    """A blip shorter than the Zenoh lease takes no service's liveliness. Its signs: a
    request goes unanswered while the arm's states stay away (quiet), or the arm stops the
    motion for want of our states. Either way the fault is a lost link's: it resumes once
    the arm's states have come for resume_settle_s after the fault (also where they never
    stopped: a one-way loss). An arm never heard again within lost_grace_s (its process
    hung while its session lives on) ends the trial, as an unanswered request does."""
    from leafbot.services.arm.heartbeat import SILENT
    from leafbot.services.orchestrator.service import LOST, Orchestrator, StepFailed, TrialRun

    published: list[object] = []
    orch = _offline_orchestrator(published, all_alive=True)
    orch._all_back_since -= orch.cfg.resume_settle_s  # everything up for long
    orch.run = TrialRun(trial=1, queue=CandidateQueue())
    orch.machine.current_state_value = "offset"
    orch.on_arm_state(_arm_state_now())
    with orch._arm_lock:  # the arm's states have come for long
        orch._arm_back_since -= 100.0

    def blip(self) -> None:
        if sign == "arm_stopped":  # states come; ours did not reach the arm
            self.on_arm_state(_arm_state_now())
            raise StepFailed(f"arm move_joints: {SILENT} for 1.0 s: stopped", link_lost=True)
        with self._arm_lock:  # the last arm state came 2 s ago, none since
            self._arm_seen_at -= 2.0
        raise StepFailed("arm move_joints: request failed: Timeout", request_failed=True)

    def settle() -> None:
        with orch._arm_lock:
            orch._arm_back_since -= orch.cfg.resume_settle_s
        orch._link_fault_at -= orch.cfg.resume_settle_s

    orch.ACTIONS = {**Orchestrator.ACTIONS, "offset": blip}
    orch._run_until_rest()
    assert orch.machine.state_id == "fault" and orch._resumable_fault
    heard = "the arm heard none of ours" if sign == "arm_stopped" else "no arm state for 2.0 s"
    assert f"{LOST}link ({heard})" in orch.run.ended_because
    if sign == "arm_hung":
        assert not orch._auto_resume_due()
        orch._loss_deadline -= orch.cfg.lost_grace_s + 1.0
        orch._expire_provisional()
        assert not orch._resumable_fault and not orch._awaiting_link
        summaries = [m for m in published if type(m).__name__ == "TrialSummary"]
        assert len(summaries) == 1 and "lost link" in summaries[0].ended_because
        return
    if sign == "quiet":
        assert not orch._auto_resume_due()  # the link is still quiet
        orch.on_arm_state(_arm_state_now())  # back
    assert not orch._auto_resume_due()  # heard, but not for resume_settle_s since the fault
    settle()
    assert orch._auto_resume_due()
    orch._loss_deadline -= orch.cfg.lost_grace_s + 1.0  # heard again: no deadline ends it
    orch._expire_provisional()
    assert orch._resumable_fault and orch._auto_resume_due()


def test_the_loop_counts_the_faults_a_trial_resumed_from_by_itself():
    """Each resume the loop makes by itself counts towards max_resumes."""
    import threading

    from leafbot.services.orchestrator.service import TrialRun

    orch = _offline_orchestrator(all_alive=True)
    orch.run = TrialRun(trial=1, queue=CandidateQueue())
    calls: list[bool] = []
    orch._auto_resume_due = lambda: not calls  # one fault, due now

    def begin(resume_only: bool = False) -> None:
        calls.append(resume_only)
        orch.ctx.stop.set()

    orch._begin = begin
    worker = threading.Thread(target=orch.loop, daemon=True)
    worker.start()
    worker.join(5.0)
    assert calls == [True] and orch.run.auto_resumes == 1


def test_an_unanswered_request_while_the_arm_is_heard_stays_provisional():
    """States coming all along: an unanswered request is no sign of a lost link by itself."""
    from leafbot.services.orchestrator.service import Orchestrator, StepFailed, TrialRun

    orch = _offline_orchestrator(all_alive=True)
    orch.run = TrialRun(trial=1, queue=CandidateQueue())
    orch.machine.current_state_value = "check"

    def unanswered(self) -> None:
        self.on_arm_state(_arm_state_now())
        raise StepFailed("arm check: request failed: Timeout", request_failed=True)

    orch.ACTIONS = {**Orchestrator.ACTIONS, "check": unanswered}
    orch._run_until_rest()
    assert "a lost link?" in orch.run.ended_because
    assert orch._loss_deadline is not None and not orch._awaiting_link


def test_a_trial_resumes_by_itself_at_most_max_resumes_times():
    """A link that keeps failing (or a service that keeps flapping) must not keep a trial
    going round for ever: past max_resumes the next fault ends it."""
    from leafbot.services.orchestrator.service import LOST, Orchestrator, TrialRun

    published: list[object] = []
    orch = _offline_orchestrator(published, all_alive=True)
    orch.run = TrialRun(trial=1, queue=CandidateQueue())
    orch.run.auto_resumes = orch.cfg.max_resumes
    orch.machine.current_state_value = "home"

    def lost(self) -> None:
        self.on_alive("arm", False)
        self.check_interrupt()

    orch.ACTIONS = {**Orchestrator.ACTIONS, "home": lost}
    orch._run_until_rest()
    assert orch.machine.state_id == "fault" and not orch._resumable_fault
    assert f"{LOST}arm" in orch.run.ended_because and "no more" in orch.run.ended_because
    summaries = [m for m in published if type(m).__name__ == "TrialSummary"]
    assert len(summaries) == 1


def test_an_unanswered_command_is_sent_again_with_its_id_then_the_step_fails():
    """A motion or cutter command unanswered in time is sent again, the same command with
    the same id (the services answer a repeat as the first), request_retries times; then
    the step fails as an unanswered request; a viability check too. An error reply and the
    safe stop are sent once; after an e-stop nothing but the safe stop goes out."""
    from leafbot.schemas import CutterReply, Header
    from leafbot.services.bus.errors import RequestError, RequestTimeout
    from leafbot.services.orchestrator.service import StepFailed, Stopped

    orch = _offline_orchestrator()
    sent: list[object] = []
    failures = [0]
    h = Header(stamp_ns=0, seq=1, frame_id="base", source="t")

    def request(key, cmd, reply_type, timeout_s):
        sent.append(cmd)
        if failures[0] > 0:
            failures[0] -= 1
            raise RequestTimeout(key, "no reply")
        return reply_type(header=h, command_id=cmd.command_id, accepted=True)

    orch.ctx.bus.request = request
    assert orch.cfg.request_retries == 1
    failures[0] = 1  # the first goes unanswered, the second is answered
    assert orch.arm("home").accepted
    assert len(sent) == 2 and sent[0] is sent[1]  # the same command, the same id
    sent.clear()
    failures[0] = 1
    assert isinstance(orch.cutter("arm"), CutterReply) and len(sent) == 2
    sent.clear()
    failures[0] = 2  # unanswered twice: the step fails
    with pytest.raises(StepFailed) as failed:
        orch.arm("move_linear", pose=Pose(position=(0.4, 0.0, 0.3)))
    assert failed.value.request_failed and "arm move_linear" in str(failed.value)
    assert len(sent) == 2
    sent.clear()
    failures[0] = 1  # a check unanswered once: sent again, with its id
    assert orch.arm("check", pose=Pose(position=(0.4, 0.0, 0.3))).accepted
    assert len(sent) == 2 and sent[0] is sent[1]
    sent.clear()
    failures[0] = 2
    with pytest.raises(StepFailed):
        orch.arm("check", pose=Pose(position=(0.4, 0.0, 0.3)))
    assert len(sent) == 2
    sent.clear()
    orch.ctx.bus.request = lambda *a, **k: (sent.append(a), raise_(RequestError(a[0], "boom")))
    with pytest.raises(StepFailed):  # an error reply: the service answered, no repeat
        orch.cutter("cut")
    assert len(sent) == 1
    orch = _offline_orchestrator()  # its own safe stop, not the test's stand-in
    orch.ctx.bus.request = request
    del orch._safe_stop
    sent.clear()
    failures[0] = 4
    orch._estopped = True
    with pytest.raises(Stopped):  # nothing goes out once an e-stop has come
        orch.arm("move_linear", pose=Pose(position=(0.4, 0.0, 0.3)))
    assert sent == []
    orch._safe_stop()  # a stop and a disarm, each once, both unanswered: no exception
    assert sorted(c.kind for c in sent) == ["disarm", "stop"]


def test_a_safe_stop_disarms_while_the_arm_has_not_answered_its_stop():
    """The e-stop's stop and disarm go out side by side: an arm that does not answer (its
    process hung, its link gone) must not hold back the cutter's disarm by its timeout."""
    import threading

    from leafbot.schemas import Header

    orch = _offline_orchestrator()
    del orch._safe_stop
    disarmed = threading.Event()
    seen_by_the_arm: list[bool] = []
    h = Header(stamp_ns=0, seq=1, frame_id="base", source="t")

    def request(key, cmd, reply_type, timeout_s):
        if cmd.kind == "stop":  # the arm answers only once the disarm has gone out, if ever
            seen_by_the_arm.append(disarmed.wait(2.0))
        else:
            disarmed.set()
        return reply_type(header=h, command_id=cmd.command_id, accepted=True)

    orch.ctx.bus.request = request
    orch._safe_stop()
    assert seen_by_the_arm == [True]


def test_a_command_that_follows_the_estops_own_stop_is_made_safe_again():
    """A step's command that went out after the e-stop's stop and disarm (it passed its
    look at the e-stop just before it came) reaches the cutter last and would leave it
    armed: the step, stopped by the e-stop, makes the robot safe once more."""
    from leafbot.schemas import Header
    from leafbot.services.orchestrator.service import Orchestrator, TrialRun

    orch = _offline_orchestrator()
    del orch._safe_stop
    orch.run = TrialRun(trial=1, queue=CandidateQueue())
    orch.machine.current_state_value = "approach"
    sent: list[str] = []
    h = Header(stamp_ns=0, seq=1, frame_id="base", source="t")

    def request(key, cmd, reply_type, timeout_s):
        sent.append(cmd.kind)
        if cmd.kind == "arm" and "disarm" not in sent:
            orch.emergency_stop("e-stop command")  # lands while the arm command is out
        return reply_type(header=h, command_id=cmd.command_id, accepted=True)

    orch.ctx.bus.request = request

    def approach(self) -> None:
        self.cutter("arm")

    orch.ACTIONS = {**Orchestrator.ACTIONS, "approach": approach}
    orch._run_until_rest()
    assert orch.machine.state_id == "estop"
    assert sent[0] == "arm" and sent[-1] in ("stop", "disarm")
    assert sent.count("disarm") == 2  # the e-stop's, and once more after the arm


def raise_(exc: Exception):
    raise exc


def _checking_orchestrator(**cfg):
    """An offline orchestrator with these `[orchestrator]` settings, whose arm calls every
    leaf reachable and viable, and the events it sends: (orchestrator, [(event, reason)])."""
    import msgspec

    from leafbot.schemas import ArmReply, Header

    orch = _offline_orchestrator()
    orch.cfg = msgspec.structs.replace(orch.cfg, **cfg)
    h = Header(stamp_ns=0, seq=1, frame_id="base", source="arm")
    orch.arm = lambda kind, **f: ArmReply(
        header=h, command_id="c1", accepted=True, viable=True, detail={"candidate": True}
    )
    sent: list[tuple[str, str]] = []
    orch.send = lambda event, reason="": sent.append((event, reason))
    return orch, sent


def test_the_check_calls_a_reachable_leaf_with_an_unsure_stem_end_a_candidate():
    """orchestrator.min_stem_confidence: reachable, but perception unsure which end is the
    stem: a candidate with the reason, not viable (as a partly hidden leaf)."""
    import msgspec

    orch, _ = _checking_orchestrator(min_stem_confidence=0.9)
    q = CandidateQueue()
    one = leaf(1, (0.5, 0.0, 0.4), stem=(0.45, 0.0, 0.4))
    two = leaf(2, (0.5, 0.2, 0.4), stem=(0.45, 0.2, 0.4))
    q.refresh([msgspec.structs.replace(one, stem_confidence=0.8),
               msgspec.structs.replace(two, stem_confidence=0.97)])  # fmt: skip
    by_id = {t.candidate.candidate_id: t for t in q.targets}
    unsure, sure = by_id[1], by_id[2]
    orch.assess(unsure)
    orch.assess(sure)
    assert unsure.label == "candidate" and "stem end unsure" in unsure.reason
    assert sure.label == "viable"


def test_a_partly_hidden_reachable_leaf_is_tried_only_while_the_trial_has_no_leaf():
    """orchestrator.fallback_hidden_outline: with no leaf believed cut and none seen whole
    left, the reachable leaves hidden at most that much become viable and are selected; once
    a leaf is believed cut, they stay (or become again) candidates and the trial ends."""
    from types import SimpleNamespace

    import msgspec

    from leafbot.schemas import AttemptRecord
    from leafbot.services.orchestrator.service import TrialRun

    def trial(believed_cut: bool) -> tuple[TrialRun, list[tuple[str, str]]]:
        orch, sent = _checking_orchestrator(max_hidden_outline=0.002, fallback_hidden_outline=0.05)
        q = CandidateQueue()
        base = leaf(1, (0.5, 0.0, 0.4), stem=(0.45, 0.0, 0.4))
        q.refresh([
            msgspec.structs.replace(base, hidden_outline=0.03),
            msgspec.structs.replace(leaf(2, (0.5, 0.2, 0.4)), hidden_outline=0.4),
        ])  # fmt: skip
        for t in q.targets:
            orch.assess(t)
        assert [t.label for t in q.targets] == ["candidate", "candidate"]
        assert [t.hidden_fallback for t in q.targets] == [True, False]
        orch.run = TrialRun(trial=1, queue=q)
        if believed_cut:
            orch.run.attempts.append(
                AttemptRecord(attempt=1, candidate_id=9, viable=True, reason="", believed_cut=True)
            )
        orch.do_select()
        orch.trial_pub = SimpleNamespace(header=lambda f="": None)
        assert orch.summary().counts["fallback"] == (0 if believed_cut else 1)
        return orch.run, sent

    run, sent = trial(believed_cut=False)
    assert run.target is not None and run.target.candidate.candidate_id == 1
    assert run.target.label == "viable" and run.queue.counts()["viable"] == 1
    assert sent[-1][0] == "selected" and "1 partly hidden" in sent[-1][1]
    run, sent = trial(believed_cut=True)
    assert run.target is None and sent[-1] == ("selected", "queue empty")
    assert run.queue.counts()["viable"] == 0
    # promoted, then a leaf believed cut: the promoted leaves not tried yet are candidates
    # again, with their reason, and the trial ends
    run, _ = trial(believed_cut=False)
    q = run.queue
    other = msgspec.structs.replace(leaf(3, (0.5, -0.2, 0.4)), hidden_outline=0.01)
    q.refresh([t.candidate for t in q.targets] + [other])
    third = next(t for t in q.targets if t.candidate.candidate_id == 3)
    third.checked, third.label, third.reason = True, "candidate", "partly hidden: 1.0 %"
    third.hidden_fallback = True
    q.promote_hidden()
    assert third.label == "viable"
    assert q.demote_hidden() == 1
    assert (third.label, third.reason) == ("candidate", "partly hidden: 1.0 %")
    assert run.target.label == "viable"  # the one tried stays as it was counted
    assert q.next(np.zeros(3)) is None


def test_a_leaf_seen_whole_is_tried_before_any_partly_hidden_one():
    """The fallback waits for the queue of leaves seen whole: with one left, it is selected
    and nothing is promoted."""
    import msgspec

    from leafbot.services.orchestrator.service import TrialRun

    orch, sent = _checking_orchestrator(max_hidden_outline=0.002)
    q = CandidateQueue()
    q.refresh([msgspec.structs.replace(leaf(1, (0.5, 0.0, 0.4)), hidden_outline=0.03),
               msgspec.structs.replace(leaf(2, (0.7, 0.2, 0.4)), hidden_outline=0.0)])  # fmt: skip
    for t in q.targets:
        orch.assess(t)
    orch.run = TrialRun(trial=1, queue=q)
    orch.do_select()
    assert orch.run.target.candidate.candidate_id == 2
    assert "partly hidden" not in sent[-1][1]
    assert q.targets[0].label == "candidate" and q.targets[0].hidden_fallback


def test_a_target_checked_in_an_earlier_view_is_checked_again_before_it_is_tried():
    """orchestrator.recheck_stale: a leaf found viable in the first view is checked again
    once a later view (after an attempt) is the latest; the arm's answer then decides,
    and a leaf checked in the latest view is not checked twice. Off: the first answer."""
    from leafbot.schemas import ArmReply, Header
    from leafbot.services.orchestrator.service import TrialRun

    h = Header(stamp_ns=0, seq=1, frame_id="base", source="arm")
    for recheck in (True, False):
        orch, sent = _checking_orchestrator(recheck_stale=recheck)
        answers = iter([True, False])  # viable in the first view, blocked in the next
        checks: list[int] = []

        def arm(kind, answers=answers, checks=checks, **f):
            viable = next(answers)
            checks.append(int(viable))
            return ArmReply(
                header=h, command_id="c", accepted=True, viable=viable,
                reason="" if viable else "collision: a branch", detail={"candidate": True},
            )  # fmt: skip

        orch.arm = arm
        q = CandidateQueue()
        q.refresh([leaf(1, (0.5, 0.0, 0.4), stem=(0.45, 0.0, 0.4))])
        orch.run = TrialRun(trial=1, queue=q, frame_seq=10)
        (t,) = q.targets
        orch.assess(t)
        assert t.label == "viable" and t.checked_frame == 10
        orch.run.target = t
        orch.do_check()  # the same view: no second check
        assert checks == [1] and sent[-1] == ("checked", "viable")
        orch.run.frame_seq = 11  # an attempt, then a fresh view
        orch.do_check()
        if recheck:
            assert checks == [1, 0] and t.label == "candidate" and t.checked_frame == 11
            assert sent[-1] == ("checked", "not viable: collision: a branch")
        else:
            assert checks == [1] and sent[-1] == ("checked", "viable")


def test_a_recheck_keeps_nothing_of_the_first_answer():
    """A target checked again whose latest detection is too small is not viable, and
    keeps neither the offset joints nor the way back of its first check (they belonged to
    the plan that check chose)."""
    import msgspec

    from leafbot.schemas import ArmReply, Header
    from leafbot.services.orchestrator.service import TrialRun

    orch, sent = _checking_orchestrator(recheck_stale=True)
    h = Header(stamp_ns=0, seq=1, frame_id="base", source="arm")
    orch.arm = lambda kind, **f: ArmReply(
        header=h, command_id="c", accepted=True, viable=True, detail={"candidate": True},
        offset_joints_rad=[0.1] * 6,
    )  # fmt: skip
    q = CandidateQueue()
    first = leaf(1, (0.5, 0.0, 0.4), stem=(0.45, 0.0, 0.4))
    q.refresh([first])
    orch.run = TrialRun(trial=1, queue=q, frame_seq=10)
    (t,) = q.targets
    orch.assess(t)
    assert t.label == "viable" and t.offset_joints_rad is not None
    q.refresh([msgspec.structs.replace(first, size_m=[0.03, 0.02, 0.001])])  # seen smaller
    orch.run.frame_seq, orch.run.target = 11, t
    orch.do_check()
    assert t.label != "viable" and "shorter" in t.reason and t.offset_joints_rad is None
    assert sent[-1][0] == "checked" and sent[-1][1].startswith("not viable")


def test_a_perception_timeout_says_what_came_while_it_waited() -> None:
    """No fresh candidates in time: the fault's reason tells a silent perception (nothing
    came) from one answering only for stale frames (a camera or link that lags), with the
    newest frame's age; a frame taken after the request ends the wait."""
    import threading
    import time

    import msgspec

    from leafbot.schemas import Header, LeafCandidates, keys
    from leafbot.services.orchestrator.service import StepFailed

    orch = _offline_orchestrator()
    orch.cfg = msgspec.structs.replace(orch.cfg, perception_timeout_s=0.3)

    def answer(seq: int, stamp_ns: int) -> LeafCandidates:
        return LeafCandidates(header=Header(stamp_ns=0, seq=seq, frame_id="camera", source="t"),
                              frame_seq=seq, frame_stamp_ns=stamp_ns,
                              camera_pose=Pose(position=(0, 0, 0)), method="t", candidates=[],
                              timing_ms={"total": 10.0})  # fmt: skip

    orch.ctx.bus.renewed = []
    with pytest.raises(StepFailed) as silent:
        orch.perceive_fresh()
    assert "no candidates message came)" in str(silent.value)
    # half the wait with nothing at all: the subscription was declared afresh, once
    assert orch.ctx.bus.renewed == [keys.PERCEPTION_CANDIDATES]
    stale_ns = time.time_ns() - 2_000_000_000  # a frame taken 2 s before the request
    orch.candidates.set(answer(4, stale_ns))
    with pytest.raises(StepFailed) as before:
        orch.perceive_fresh()
    assert "the last, before the wait, was for frame 4" in str(before.value)
    orch.ctx.bus.renewed = []
    stop = threading.Event()

    def stale_answers() -> None:
        seq = 5
        while not stop.wait(0.05):
            orch.candidates.set(answer(seq, stale_ns))
            seq += 1

    feeder = threading.Thread(target=stale_answers)
    feeder.start()
    try:
        with pytest.raises(StepFailed) as lagging:
            orch.perceive_fresh()
    finally:
        stop.set()
        feeder.join()
    why = str(lagging.value)
    assert "candidates messages came, all for frames taken before the request" in why
    assert orch.ctx.bus.renewed == []  # messages came: the subscription works
    newest = orch.candidates.get()
    assert newest is not None and f"frame {newest.frame_seq}, " in why
    age_s = float(why.split(f"frame {newest.frame_seq}, ")[1].split(" s before")[0])
    assert 1.9 < age_s < 10.0  # 2 s and the two timeouts before this wait
    # (stamped when it is delivered, 50 ms into the wait: a stamp taken before the call, 1 ms
    # ahead, fell before the request on a loaded machine, and the answer counted as stale)
    delivered: list[LeafCandidates] = []

    def deliver() -> None:
        delivered.append(answer(99, time.time_ns()))
        orch.candidates.set(delivered[0])

    threading.Timer(0.05, deliver).start()
    assert orch.perceive_fresh() is delivered[0]


def test_a_second_start_before_the_loop_takes_the_first_is_refused() -> None:
    """Two starts in a row, before the worker leaves IDLE: the first trial is the one that
    runs (a follower of it, `leafbot trial start`, would wait in vain for its number)."""
    from types import SimpleNamespace

    from leafbot.schemas import Header, OrchestratorCommand

    orch = _offline_orchestrator(all_alive=True)
    orch.state_pub = SimpleNamespace(
        header=lambda f="": Header(stamp_ns=0, seq=0, frame_id=f, source="orchestrator")
    )

    def start(trial: int):
        return orch.handle_command(
            OrchestratorCommand(
                header=Header(stamp_ns=0, seq=trial, frame_id="", source="test"),
                command_id=f"s{trial}",
                kind="start",
                trial=trial,
            )
        )

    first, second = start(7), start(8)
    assert first.accepted and (second.accepted, second.reason) == (False, "a start is pending")
    assert orch._requested_trial == 7
    orch._start.clear()  # the worker took it
    assert start(9).accepted and orch._requested_trial == 9


def _command(orch, kind: str):
    from types import SimpleNamespace

    from leafbot.schemas import Header, OrchestratorCommand

    orch.state_pub = SimpleNamespace(
        header=lambda f="": Header(stamp_ns=0, seq=0, frame_id=f, source="orchestrator"),
        put=lambda m: None,
    )
    return orch.handle_command(
        OrchestratorCommand(
            header=Header(stamp_ns=0, seq=1, frame_id="", source="test"),
            command_id=f"c-{kind}",
            kind=kind,
        )
    )


def _attempt(n: int, *, perception_s: float = 0.3, actuation_s: float = 6.0, **kw):
    from leafbot.schemas import AttemptRecord

    return AttemptRecord(
        attempt=n,
        candidate_id=n,
        viable=True,
        perception_s=perception_s,
        actuation_s=actuation_s,
        overall_s=perception_s + actuation_s,
        **kw,
    )


def _summaries(published: list) -> list:
    from leafbot.schemas import TrialSummary

    return [m for m in published if isinstance(m, TrialSummary)]


def _lost_service_fault(published: list, service: str, state: str, trial: int, **cfg):
    """An offline orchestrator (every service seen alive, then `service` lost) whose trial
    was in `state` when the resumable fault came; `cfg` replaces orchestrator settings."""
    import msgspec

    from leafbot.services.orchestrator.service import TrialRun

    orch = _offline_orchestrator(published, all_alive=True)
    if cfg:
        orch.cfg = msgspec.structs.replace(orch.cfg, **cfg)
    orch.run = TrialRun(trial=trial, queue=CandidateQueue())
    orch.machine.current_state_value = state
    orch.on_alive(service, False)
    orch._fault(f"lost {service}", resumable=True)
    return orch


def test_an_estop_ends_the_trial_under_way_with_one_summary():
    """An e-stop mid-trial ends it: the worker, stopped by it, keeps the attempt it cut
    short (interrupted) and sends the summary; a fault the stopped step raises next,
    racing the e-stop, sends no second one. A paused trial's e-stop sends it at once."""
    from leafbot.services.orchestrator.service import TrialRun

    published: list[object] = []
    orch = _offline_orchestrator(published)
    q = CandidateQueue()
    q.refresh([leaf(1, (0.5, 0, 0.3))])
    orch.run = TrialRun(trial=4, queue=q)
    orch.run.attempts.append(_attempt(1))
    orch.run.target = q.next(np.zeros(3))
    orch.machine.current_state_value = "offset"
    orch.emergency_stop("e-stop command")
    assert orch.machine.state_id == "estop"
    orch._run_until_rest()  # the worker's next look: E-STOP, between two steps
    orch._fault("estop")  # the step's own view of the same e-stop, a moment later
    summaries = _summaries(published)
    assert [(s.trial, s.ended_because) for s in summaries] == [(4, "e-stop: e-stop command")]
    made, cut_short = summaries[0].attempts
    assert not made.interrupted and cut_short.interrupted and "e-stop" in cut_short.reason
    assert summaries[0].times_s["overall"]["n"] == 1
    paused: list[object] = []
    orch = _offline_orchestrator(paused)
    orch.run = TrialRun(trial=5, queue=CandidateQueue())
    orch.machine.current_state_value = "paused"
    orch.emergency_stop("e-stop command")
    assert [s.ended_because for s in _summaries(paused)] == ["e-stop: e-stop command"]


def test_a_resume_is_refused_after_a_fault_that_ended_the_trial():
    from leafbot.services.orchestrator.service import TrialRun

    published: list[object] = []
    orch = _offline_orchestrator(published, all_alive=True)
    orch.run = TrialRun(trial=2, queue=CandidateQueue())
    orch.machine.current_state_value = "check"
    orch._fault("arm check: no reply")  # not resumable: the trial ends, its summary out
    assert orch.machine.state_id == "fault"
    reply = _command(orch, "resume")
    assert not reply.accepted and "ended the trial" in reply.reason
    assert not orch._start.is_set()
    assert _command(orch, "reset").accepted


def test_interrupted_attempts_stay_out_of_the_times_and_the_attempt_count():
    from leafbot.services.orchestrator import stats
    from leafbot.services.orchestrator.service import TrialRun

    orch = _offline_orchestrator()
    orch.run = TrialRun(trial=1, queue=CandidateQueue())
    orch.run.attempts += [
        _attempt(1, actuation_s=6.0),
        _attempt(2, actuation_s=0.4, interrupted=True, reason="interrupted in offset: lost arm"),
        _attempt(3, actuation_s=7.0),
    ]
    s = orch.summary()
    assert s.counts["attempts"] == 2
    assert s.times_s["actuation"]["n"] == 2 and s.times_s["actuation"]["min"] == 6.0
    as_dicts = [{"viable": True, "interrupted": a.interrupted, "perception_s": a.perception_s,
                 "actuation_s": a.actuation_s, "overall_s": a.overall_s}
                for a in orch.run.attempts]  # fmt: skip
    assert stats.attempt_times(as_dicts) == s.times_s  # (the demo's summary.json: the same)


def test_the_attempt_limit_is_the_trials_end_reason():
    import msgspec

    from leafbot.services.orchestrator.service import TrialRun

    published: list[object] = []
    orch = _offline_orchestrator(published)
    orch.cfg = msgspec.structs.replace(orch.cfg, max_attempts=2)
    orch.run = TrialRun(trial=1, queue=CandidateQueue())
    orch.run.attempts += [_attempt(1), _attempt(2, interrupted=True), _attempt(3)]
    orch.machine.current_state_value = "select"
    orch.do_select()
    assert orch.machine.state_id == "done"
    assert orch.run.ended_because == "attempt limit 2 reached"
    # the interrupted one is no attempt of its own: a limit of 3 is not reached
    orch.cfg = msgspec.structs.replace(orch.cfg, max_attempts=3)
    orch.run.ended_because = ""
    orch.machine.current_state_value = "select"
    orch.do_select()
    assert orch.run.ended_because == "queue empty"


@pytest.mark.parametrize("verify", [True, False])
def test_every_attempt_carries_the_one_view_its_leaf_was_chosen_from(verify: bool):
    """The view after an attempt is taken whether or not it verifies the cut (the next
    leaf is chosen from it, not from the stale queue), and its time is the next
    attempt's: each attempt's perception time is one perception's, the first's too."""
    from types import SimpleNamespace

    import msgspec

    from leafbot.services.orchestrator.service import TrialRun

    orch = _offline_orchestrator()
    orch.cfg = msgspec.structs.replace(orch.cfg, verify=verify)
    q = CandidateQueue()
    q.refresh([leaf(1, (0.5, 0, 0.3)), leaf(2, (0.7, 0, 0.3))])
    orch.run = TrialRun(trial=1, queue=q)
    orch.run.target = q.next(np.zeros(3))
    orch.run.gates_closed_on_target = True
    orch.run.attempt_perception_s = 0.3  # the first view's

    def perceive_fresh():
        orch.run.attempt_perception_s += 0.25
        return SimpleNamespace(candidates=[leaf(7, (0.7, 0, 0.3))], frame_seq=42)

    orch.perceive_fresh = perceive_fresh
    orch.cutter = lambda kind, **kw: None
    orch.machine.current_state_value = "verify"
    orch.do_verify()
    (made,) = orch.run.attempts
    assert made.perception_s == pytest.approx(0.3)
    assert orch.run.attempt_perception_s == pytest.approx(0.25)  # the next attempt's view
    assert orch.run.frame_seq == 42 and [t.candidate.candidate_id for t in q.targets] == [7]
    # leaf 1 is gone from the fresh view: believed cut, verified or on the cutter's word
    assert made.believed_cut


def test_a_resumable_fault_that_is_not_resumed_in_time_ends_the_trial():
    """A lost service that never comes back: the fault does not hold the trial open for
    ever; after `resume_wait_s` its summary goes out, and a resume is refused."""
    published: list[object] = []
    orch = _lost_service_fault(published, "arm", "offset", trial=3)
    assert orch._resumable_fault
    orch._expire_resumable()  # not yet
    assert not _summaries(published)
    orch._resumable_since -= orch.cfg.resume_wait_s + 1.0
    orch._expire_resumable()
    (summary,) = _summaries(published)
    assert summary.ended_because == "fault: lost arm; not resumed within 300 s (arm still gone)"
    assert not orch._resumable_fault
    assert not _command(orch, "resume").accepted


def test_a_pause_keeps_the_attempt_it_cut_short_and_the_leaf_is_tried_again():
    from leafbot.services.orchestrator.service import TrialRun

    orch = _offline_orchestrator()
    q = CandidateQueue()
    q.refresh([leaf(1, (0.5, 0, 0.3))])
    orch.run = TrialRun(trial=1, queue=q)
    orch.run.target = q.next(np.zeros(3))
    orch.run.attempt_perception_s = 0.3
    orch.machine.current_state_value = "retreat"
    orch._interrupt_kind = "pause"
    orch._interrupt.set()
    orch._run_until_rest()
    assert orch.machine.state_id == "paused"
    (cut_short,) = orch.run.attempts
    assert cut_short.interrupted and "pause" in cut_short.reason
    assert orch.run.target is None and len(q) == 1  # untried again: chosen after the resume


def test_with_resume_after_fault_off_a_lost_services_fault_waits_for_a_resume_by_hand():
    """`orchestrator.resume_after_fault = false`: the trial stays open in FAULT (no
    summary), does not resume by itself once all are back, and takes a `resume`; the
    wait's limit does not end it while all are back."""
    published: list[object] = []
    orch = _lost_service_fault(published, "arm", "approach", trial=6, resume_after_fault=False)
    assert orch.machine.state_id == "fault" and orch._resumable_fault
    orch.on_alive("arm", True)
    orch._all_back_since -= 60.0  # back, and settled long since
    assert not orch._auto_resume_due()
    orch._resumable_since -= orch.cfg.resume_wait_s + 1.0
    orch._expire_resumable()  # all back: the trial waits for the operator
    assert orch._resumable_fault
    assert not _summaries(published)
    assert _command(orch, "resume").accepted


def test_a_resume_taken_as_the_trial_expires_does_not_go_on_with_it():
    """A `resume` accepted, then the fault's wait ran out before the worker took it (the
    summary is out): the worker does not go on with a trial that has ended."""
    published: list[object] = []
    orch = _lost_service_fault(published, "camera", "offset", trial=7)
    assert _command(orch, "resume").accepted
    orch._resumable_since -= orch.cfg.resume_wait_s + 1.0
    orch._expire_resumable()  # the camera is still gone: the trial ends
    assert orch.run.summary_sent
    orch._begin()
    assert orch.machine.state_id == "fault"
    left = [e for e in published if getattr(e, "from_state", "") == "FAULT"]
    assert left == []  # (without the check, FAULT -> HOME "resume command")


def _estop_case(action, state: str = "offset", gates_closed: bool = False, cut_sent=None):
    """An offline orchestrator in `state` with a target, its step replaced by `action`
    (given the orchestrator), run once; (the summaries it sent, the orchestrator)."""
    from leafbot.services.orchestrator.service import Orchestrator, TrialRun

    published: list[object] = []
    orch = _offline_orchestrator(published)
    q = CandidateQueue()
    q.refresh([leaf(1, (0.5, 0, 0.3))])
    orch.run = TrialRun(trial=3, queue=q)
    orch.run.target = q.next(np.zeros(3))
    orch.run.gates_closed_on_target = gates_closed
    orch.run.cut_sent = gates_closed if cut_sent is None else cut_sent
    orch.machine.current_state_value = state
    orch.ACTIONS = {**Orchestrator.ACTIONS, state: action}
    orch._run_until_rest()
    return _summaries(published), orch


def test_an_estop_seen_by_the_step_ends_the_trial_as_an_estop_with_its_attempt():
    """Whatever the step saw of the e-stop (its look at it, the motion its stop aborted,
    a pause that came just before it), the trial ends as e-stopped, not as a fault, with
    the attempt it cut short, and its summary goes out once."""
    from leafbot.services.orchestrator.service import StepFailed, Stopped

    def looks(self) -> None:
        self.emergency_stop("e-stop command")
        self.check_interrupt()

    def aborted(self) -> None:  # the e-stop's stop aborted the move home
        self.emergency_stop("e-stop command")
        raise StepFailed("cannot return home: arm home aborted: stop command")

    def paused_first(self) -> None:
        self._interrupt_kind = "pause"
        self._interrupt.set()
        self.emergency_stop("e-stop command")
        raise Stopped("pause")

    for action, state in ((looks, "offset"), (aborted, "retreat"), (paused_first, "approach")):
        summaries, orch = _estop_case(action, state)
        assert orch.machine.state_id == "estop", action.__name__
        assert [s.ended_because for s in summaries] == ["e-stop: e-stop command"], action
        (cut_short,) = summaries[0].attempts
        assert cut_short.interrupted and cut_short.reason == f"interrupted in {state}: e-stop"


def test_an_attempt_interrupted_after_the_gates_closed_keeps_its_cut():
    from leafbot.services.orchestrator.service import Stopped

    def stopped(self) -> None:
        self.on_alive("arm", False)
        raise Stopped("lost arm")

    # (retreat, no cut sent: the offset or approach motion was refused, FAILED to RETREAT)
    for state, closed, sent in (("retreat", True, True), ("offset", False, False),
                                ("retreat", False, False), ("verify", False, True)):  # fmt: skip
        _, orch = _estop_case(stopped, state, gates_closed=closed, cut_sent=sent)
        (a,) = orch.run.attempts
        assert a.interrupted and a.believed_cut is closed and a.reached_cut is sent, state
        assert orch.run.queue.seen[0].tried is closed  # a leaf it cut is not tried again


def test_a_pause_seen_as_the_trial_reaches_done_lets_it_end():
    from leafbot.services.orchestrator.service import Orchestrator, TrialRun

    published: list[object] = []
    orch = _offline_orchestrator(published)
    orch.run = TrialRun(trial=8, queue=CandidateQueue())
    orch.machine.current_state_value = "select"

    def select_then_pause(self) -> None:
        Orchestrator.do_select(self)  # the queue is empty: DONE
        self._interrupt_kind = "pause"  # a pause that came meanwhile
        self._interrupt.set()

    orch.ACTIONS = {**Orchestrator.ACTIONS, "select": select_then_pause}
    orch._run_until_rest()
    assert orch.machine.state_id == "idle"
    assert [s.ended_because for s in _summaries(published)] == ["queue empty"]


def test_a_resume_charges_the_next_attempt_with_the_view_after_home_only():
    from leafbot.services.orchestrator.service import TrialRun

    orch = _offline_orchestrator(all_alive=True)
    orch.run = TrialRun(trial=2, queue=CandidateQueue())
    orch.run.attempt_perception_s = 0.3  # the view before the pause
    orch.machine.current_state_value = "paused"
    orch._run_until_rest = lambda: None
    assert _command(orch, "resume").accepted
    orch._begin()
    assert orch.machine.state_id == "home" and orch.run.attempt_perception_s == 0.0


def test_a_resumable_fault_whose_services_are_back_is_not_ended_by_its_wait():
    """At `resume_wait_s`: a fault waiting for a resume by hand with all back stays open
    (a lost link's too); an auto-resume still settling (all back just now) is let resume;
    one whose services have been back long since and that has not resumed (a flapping
    link) ends."""
    import time

    import msgspec

    from leafbot.services.orchestrator.service import TrialRun

    for by_hand, link, back_s, ends in ((True, True, 100.0, False), (False, False, 0.5, False),
                                        (False, False, 100.0, True)):  # fmt: skip
        orch = _offline_orchestrator(all_alive=True)
        orch.cfg = msgspec.structs.replace(orch.cfg, resume_after_fault=not by_hand)
        orch.run = TrialRun(trial=1, queue=CandidateQueue())
        orch.machine.current_state_value = "offset"
        orch._fault("lost link", resumable=True)
        orch._awaiting_link = link
        orch._resumable_since -= orch.cfg.resume_wait_s + 1.0
        orch._all_back_since = time.monotonic() - back_s
        orch._expire_resumable()
        assert orch._resumable_fault is not ends, (by_hand, link, back_s)
