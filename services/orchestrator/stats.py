"""Trial statistics: the paper's tables IV (retrieval counts) and V (times)."""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Sequence
from typing import Any

COUNT_KEYS = (
    "potential",
    "candidate",
    "viable",
    "captured",
    "cut",
    "clean",
    "near_miss",
    "middle",
    "collateral",
    "collisions",
)
TIME_KEYS = ("perception", "actuation", "overall")

#: The reference paper's figures (46 trials), for the side-by-side tables.
PAPER_COUNTS = {
    "potential": 63,
    "candidate": 51,
    "viable": 39,
    "captured": 27,
    "cut": 21,
    "clean": 4,
    "near_miss": 7,
}
PAPER_TIMES_S = {
    "perception": {"mean": 5.6, "median": 7.7, "min": 0.5, "max": 11.0},
    "actuation": {"mean": 10.6, "median": 8.1, "min": 4.6, "max": 61.7},
    "overall": {"mean": 16.2, "median": 15.3, "min": 6.1, "max": 62.5},
}


def describe(values: Iterable[float]) -> dict[str, float | None]:
    v = [float(x) for x in values if x is not None and math.isfinite(x)]
    if not v:
        return {"min": None, "max": None, "mean": None, "median": None, "std": None, "n": 0}
    return {
        "min": min(v),
        "max": max(v),
        "mean": statistics.fmean(v),
        "median": statistics.median(v),
        "std": statistics.pstdev(v) if len(v) > 1 else 0.0,
        "n": len(v),
    }


def made_attempt(a: Any) -> bool:
    """Whether an attempt (an `AttemptRecord` or its dict) is one the robot made: viable,
    and not interrupted (an interrupted one's times are only what it had spent by then)."""
    return bool(_field(a, "viable")) and not _field(a, "interrupted", False)


def attempt_times(attempts: Iterable[Any]) -> dict[str, dict[str, float | None]]:
    """`describe` of the perception, actuation and overall times (s) of the attempts the
    robot made (`made_attempt`); each attempt an `AttemptRecord` or its dict."""
    made = [a for a in attempts if made_attempt(a)]
    return {k: describe(_field(a, f"{k}_s") for a in made) for k in TIME_KEYS}


def _field(a: Any, name: str, default: Any = None) -> Any:
    return a.get(name, default) if isinstance(a, dict) else getattr(a, name, default)


def rates(counts: dict[str, int]) -> dict[str, float | None]:
    """The paper's rates: captured of viable, cut of captured, clean of cut."""

    def ratio(a: str, b: str) -> float | None:
        return counts.get(a, 0) / counts[b] if counts.get(b) else None

    return {
        "candidate_of_potential": ratio("candidate", "potential"),
        "viable_of_candidate": ratio("viable", "candidate"),
        "captured_of_viable": ratio("captured", "viable"),
        "cut_of_captured": ratio("cut", "captured"),
        "clean_of_cut": ratio("clean", "cut"),
    }


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:5.1f} %"


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:6.2f}"


def format_tables(counts: dict[str, int], times: dict[str, dict], trials: int) -> str:
    """The two tables as text, leafbot next to the paper."""
    r = rates(counts)
    paper_r = rates(PAPER_COUNTS)
    lines = [f"Retrieval ({trials} trials; paper: 46 trials)", ""]
    lines.append(f"{'':<12}{'leafbot':>9}{'rate':>10}   {'paper':>6}{'rate':>10}")
    rate_of = {
        "captured": "captured_of_viable",
        "cut": "cut_of_captured",
        "clean": "clean_of_cut",
        "candidate": "candidate_of_potential",
        "viable": "viable_of_candidate",
    }
    for k in (
        "potential",
        "candidate",
        "viable",
        "captured",
        "cut",
        "clean",
        "near_miss",
        "middle",
        "collateral",
        "collisions",
    ):
        rk = rate_of.get(k)
        paper_v = PAPER_COUNTS.get(k)
        ours_rate = _pct(r[rk]) if rk else ""
        paper_rate = _pct(paper_r[rk]) if rk and paper_v else ""
        paper_n = "" if paper_v is None else paper_v
        lines.append(f"{k:<12}{counts.get(k, 0):>9}{ours_rate:>10}   {paper_n:>6}{paper_rate:>10}")
    lines += ["", "Times (s; perception = compute, actuation = robot time)", ""]
    lines.append(f"{'':<12}{'min':>7}{'max':>7}{'mean':>7}{'median':>7}{'std':>7}   paper mean")
    for k in TIME_KEYS:
        t = times.get(k, {})
        lines.append(
            f"{k:<12}{_num(t.get('min')):>7}{_num(t.get('max')):>7}{_num(t.get('mean')):>7}"
            f"{_num(t.get('median')):>7}{_num(t.get('std')):>7}   {PAPER_TIMES_S[k]['mean']:>6.1f}"
        )
    return "\n".join(lines)


def sum_counts(per_trial: Sequence[dict[str, int]]) -> dict[str, int]:
    total = dict.fromkeys(COUNT_KEYS, 0)
    for c in per_trial:
        for k, v in c.items():
            if k in total:
                total[k] += int(v)
    return total
