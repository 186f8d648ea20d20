"""The firmware logic as the emulator runs it: arming rules, heartbeat, switch, e-stop."""

from __future__ import annotations

from leafbot.services.cutter.core import CutterCore, CutterState, ServoConfig


def armed_core(t: float = 0.0) -> CutterCore:
    core = CutterCore(ServoConfig(close_time_s=0.25), heartbeat_timeout_s=0.3, now_s=t)
    core.heartbeat(t)
    assert core.command("arm", t) == (True, "")
    return core


def test_starts_safe_and_refuses_to_cut() -> None:
    core = CutterCore()
    assert core.state is CutterState.SAFE
    ok, reason = core.command("cut", 0.0)
    assert not ok and "not armed" in reason
    assert core.tick(1.0).cut_count == 0


def test_arming_needs_heartbeat_and_switch() -> None:
    core = CutterCore()
    assert core.command("arm", 0.0) == (False, "no live heartbeat")
    core.heartbeat(0.0)
    core.set_switch(False, 0.0)
    assert core.command("arm", 0.0) == (False, "switch is on safe")
    core.set_switch(True, 0.0)
    assert core.command("arm", 0.05)[0]


def test_a_cut_closes_the_gates_and_counts_once() -> None:
    core = armed_core()
    assert core.command("cut", 0.0)[0]
    t = 0.0
    while t < 0.4:
        t += 0.02
        core.heartbeat(t)
        s = core.tick(t)
    assert s.gates_closed and s.cut_count == 1 and s.state is CutterState.ARMED
    assert core.command("open", t)[0]


def test_heartbeat_loss_disarms_and_opens() -> None:
    core = armed_core()
    core.command("cut", 0.0)
    s = core.tick(0.31)  # no heartbeat since t = 0
    assert s.state is CutterState.SAFE
    assert core.target_pulse_us == core.servo.open_pulse_us
    assert core.last_disarm_reason == "heartbeat lost"
    assert core.tick(1.0).cut_count == 0


def test_switch_to_safe_mid_cut_stops_it() -> None:
    core = armed_core()
    core.command("cut", 0.0)
    core.heartbeat(0.1)
    core.tick(0.1)
    core.set_switch(False, 0.1)
    for i in range(20):
        core.heartbeat(0.1 + i * 0.02)
        s = core.tick(0.1 + i * 0.02)
    assert s.state is CutterState.SAFE and s.cut_count == 0 and not s.gates_closed


def test_estop_faults_and_latches() -> None:
    core = armed_core()
    core.set_estop(True, 0.0)
    assert core.state is CutterState.FAULT
    core.set_estop(False, 0.1)
    core.heartbeat(0.1)
    assert not core.command("arm", 0.1)[0]  # latched until cleared
    assert core.command("clear_fault", 0.1)[0]
    assert core.command("arm", 0.1)[0]


def test_the_emulators_heartbeat_timeout_is_real_time_at_any_time_scale() -> None:
    """The emulated firmware runs on the robot clock, the host's heartbeat on the real one
    (the service polls at 100 Hz): at 50x, a command 20 ms after the last poll is a
    heartbeat 1 robot second old, and must still find it live; a command after a 0.4 s
    stall of the polls must not."""
    from types import SimpleNamespace

    from leafbot import config
    from leafbot.runtime import SimClock
    from leafbot.services.cutter.service import make_backend

    real = [0.0]
    ctx = SimpleNamespace(
        config=config.load(overrides=["sim.time_scale=50"], environ={}),
        clock=SimClock(50.0, now=lambda: real[0]),
    )
    backend = make_backend(ctx)  # type: ignore[arg-type]
    backend.poll()  # a heartbeat
    real[0] += 0.4  # the polls stalled past the configured 0.3 s
    assert backend.command("arm") == (False, "no live heartbeat")
    backend.poll()
    real[0] += 0.02
    assert backend.command("arm") == (True, "")
