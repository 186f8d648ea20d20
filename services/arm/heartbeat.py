"""The orchestrator's state as the arm's heartbeat (as it is the cutter's).

The robot cannot count on liveliness to learn that the laptop is gone: its router keeps
a lost client's session until that client reconnects (docs/deploy.md), and a stop the
orchestrator sends in its fault cannot cross a link that is down. So a motion the
orchestrator commanded while its states were coming stops by itself once none has come
for `timeout_s` (real seconds: at time scale K the simulated arm runs K times that much of
its trajectory first). A motion commanded with no orchestrator state coming (a test, or a
tool that sends arm commands) has no heartbeat to lose and runs to its end.
"""

from __future__ import annotations

from dataclasses import dataclass

#: The arm's fault reason for such a stop starts so (the orchestrator reads it).
SILENT = "no orchestrator state"


@dataclass
class Heartbeat:
    timeout_s: float  # <= 0: off
    last_s: float | None = None  # monotonic time of the last orchestrator state
    watched: bool = False  # the motion under way is the orchestrator's, and was beating

    def beat(self, now_s: float) -> None:
        """An orchestrator state came."""
        self.last_s = now_s

    def fresh(self, now_s: float) -> bool:
        return self.last_s is not None and now_s - self.last_s <= self.timeout_s

    def motion_started(self, source: str, now_s: float) -> None:
        """A motion was accepted from `source`: watched if that is the orchestrator and its
        states are coming."""
        self.watched = self.timeout_s > 0 and source == "orchestrator" and self.fresh(now_s)

    def overdue(self, moving: bool, now_s: float) -> str:
        """Why the motion under way must stop now ("" if it need not)."""
        if not (self.watched and moving) or self.fresh(now_s):
            return ""
        assert self.last_s is not None  # watched implies a state was seen
        return f"{SILENT} for {now_s - self.last_s:.1f} s: stopped"
