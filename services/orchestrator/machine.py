"""The retrieval state machine, declared (python-statemachine checks it when the class is made).

States follow the paper's retrieval (home, perceive, select, check, offset, approach, cut,
retreat, verify) plus the ones a field robot needs: FAULT, PAUSED and E-STOP, reachable from
every active state. The machine only decides which transitions are legal; the runner
(`runner.py`) does each state's work and sends the event its outcome names. Guards read the
runner (the machine's model): `has_target`, `target_viable`, `enough_cut`.
"""

from __future__ import annotations

from statemachine import State, StateMachine

ACTIVE = ("home", "perceive", "select", "check", "offset", "approach", "cut", "retreat", "verify")


class RetrievalMachine(StateMachine):
    idle = State("IDLE", initial=True)
    home = State("HOME")
    perceive = State("PERCEIVE")
    select = State("SELECT")
    check = State("CHECK")
    offset = State("OFFSET")
    approach = State("APPROACH")
    cut = State("CUT")
    retreat = State("RETREAT")
    verify = State("VERIFY")
    done = State("DONE")
    fault = State("FAULT")
    paused = State("PAUSED")
    estop = State("E-STOP")

    start = idle.to(home) | done.to(home)
    homed = home.to(perceive)
    perceived = perceive.to(select)
    selected = select.to(check, cond="has_target") | select.to(done)
    checked = check.to(offset, cond="target_viable") | check.to(select)
    at_offset = offset.to(approach)
    at_leaf = approach.to(cut)
    severed = cut.to(retreat)
    # a motion refused or a cut that did not happen: back out and try the next leaf
    failed = offset.to(retreat) | approach.to(retreat) | cut.to(retreat)
    retreated = retreat.to(verify)
    verified = verify.to(done, cond="enough_cut") | verify.to(select)
    finish = done.to(idle)

    fail = (
        home.to(fault)
        | perceive.to(fault)
        | select.to(fault)
        | check.to(fault)
        | offset.to(fault)
        | approach.to(fault)
        | cut.to(fault)
        | retreat.to(fault)
        | verify.to(fault)
        | paused.to(fault)
    )
    pause = (
        home.to(paused)
        | perceive.to(paused)
        | select.to(paused)
        | check.to(paused)
        | offset.to(paused)
        | approach.to(paused)
        | cut.to(paused)
        | retreat.to(paused)
        | verify.to(paused)
    )
    resume = paused.to(home) | fault.to(home)
    emergency_stop = (
        idle.to(estop)
        | home.to(estop)
        | perceive.to(estop)
        | select.to(estop)
        | check.to(estop)
        | offset.to(estop)
        | approach.to(estop)
        | cut.to(estop)
        | retreat.to(estop)
        | verify.to(estop)
        | done.to(estop)
        | fault.to(estop)
        | paused.to(estop)
    )
    reset = estop.to(idle) | fault.to(idle) | paused.to(idle)

    @property
    def state_name(self) -> str:
        (state,) = self.configuration
        return state.name

    @property
    def state_id(self) -> str:
        (state,) = self.configuration
        return state.id
