"""`leafbot mcap diff A B`: two recordings compared key by key, message by message.

Messages of a key are paired in order; `perception/candidates` are paired by the frame
they answer (`frame_stamp_ns`), so two perception runs over the same replayed frames line up
even if one skipped frames. A pair is identical when everything but the header (stamps,
sequence numbers, source) is equal. Candidate pairs are matched leaf by leaf (nearest
`pose_base` position within `match_m`), giving position and orientation differences.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import msgspec
import numpy as np

from leafbot.schemas import Header, LeafCandidates
from leafbot.schemas.messages import LeafCandidate, Message

from .errors import MessageError, RecorderError
from .reading import Recording, decode_recorded

_BLANK = Header(stamp_ns=0, seq=0, frame_id="", source="")


def content_digest(message: Message) -> bytes:
    """A digest of everything in `message` except its header."""
    blank = msgspec.structs.replace(message, header=_BLANK)
    return hashlib.blake2b(msgspec.msgpack.encode(blank), digest_size=16).digest()


def quat_angle_deg(q1: tuple, q2: tuple) -> float:
    d = abs(float(np.dot(np.asarray(q1, float), np.asarray(q2, float))))
    return math.degrees(2.0 * math.acos(min(1.0, d)))


def match_candidates(
    a: list[LeafCandidate], b: list[LeafCandidate], match_m: float
) -> list[tuple[int, int, float]]:
    """Greedy nearest pairs (i, j, distance_m) of candidates within `match_m` (base frame)."""
    if not a or not b:
        return []
    pa = np.array([c.pose_base.position for c in a])
    pb = np.array([c.pose_base.position for c in b])
    d = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)
    pairs = []
    used_a: set[int] = set()
    used_b: set[int] = set()
    for flat in np.argsort(d, axis=None):
        i, j = divmod(int(flat), d.shape[1])
        if d[i, j] > match_m:
            break
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        pairs.append((i, j, float(d[i, j])))
    return pairs


@dataclass
class KeyDiff:
    key: str
    messages_a: int = 0
    messages_b: int = 0
    paired: int = 0
    identical: int = 0
    different: int = 0
    only_a: int = 0
    only_b: int = 0
    # perception/candidates only
    candidates_a: int = 0
    candidates_b: int = 0
    matched: int = 0
    position_mm: dict[str, float] = field(default_factory=dict)
    angle_deg: dict[str, float] = field(default_factory=dict)
    count_changes: int = 0  # paired frames whose candidate count differs

    @property
    def same(self) -> bool:
        return self.different == 0 and self.only_a == 0 and self.only_b == 0


def _describe(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    v = np.asarray(values)
    return {
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "p95": float(np.percentile(v, 95)),
        "max": float(v.max()),
    }


def _load(
    path: str | Path, keys: Iterable[str] | None, notes: list[str] | None = None
) -> dict[str, list[tuple[object, Message]]]:
    """Per key: (pairing id, message) in file order. With `notes`, a message that does not
    decode and a corrupt chunk are passed over and said there (else they raise), and so is
    damage at the end (a truncated file)."""
    out: dict[str, list[tuple[object, Message]]] = {}
    bad: dict[str, int] = {}
    with Recording(path) as rec:
        for r in rec.messages(keys, skip_corrupt=notes is not None):
            try:
                msg = decode_recorded(r, path)
            except MessageError:
                if notes is None:
                    raise
                bad[r.key] = bad.get(r.key, 0) + 1
                continue
            lst = out.setdefault(r.key, [])
            pid = msg.frame_stamp_ns if isinstance(msg, LeafCandidates) else len(lst)
            if isinstance(msg, LeafCandidates):
                lst.append((pid, msg))
            else:  # keep only a digest of what may be a large message
                lst.append((pid, content_digest(msg)))  # type: ignore[arg-type]
        if notes is not None:
            notes.extend(f"{path}: {n} message(s) on {k} do not decode" for k, n in bad.items())
            notes.extend(f"{path}: skipped {e}" for e in rec.skipped)
            if rec.damage is not None:
                notes.append(f"{path}: {rec.damage}")
    return out


def diff(
    a: str | Path,
    b: str | Path,
    keys: Iterable[str] | None = None,
    match_m: float = 0.02,
    notes: list[str] | None = None,
) -> list[KeyDiff]:
    """Per key, how the two recordings compare. `notes`: collect what could not be read
    in either (undecodable messages, corrupt chunks, a truncated end) instead of raising."""
    keys = list(keys or [])
    ma, mb = _load(a, keys, notes), _load(b, keys, notes)
    result = []
    for key in sorted(set(ma) | set(mb)):
        la, lb = ma.get(key, []), mb.get(key, [])
        kd = KeyDiff(key, messages_a=len(la), messages_b=len(lb))
        da = dict(la)
        db = dict(lb)
        common = [pid for pid, _ in la if pid in db]
        kd.only_a = sum(1 for pid, _ in la if pid not in db)
        kd.only_b = sum(1 for pid, _ in lb if pid not in da)
        kd.paired = len(common)
        pos, ang = [], []
        for pid in common:
            x, y = da[pid], db[pid]
            if isinstance(x, LeafCandidates) and isinstance(y, LeafCandidates):
                same = content_digest(x) == content_digest(y)
                kd.candidates_a += len(x.candidates)
                kd.candidates_b += len(y.candidates)
                if len(x.candidates) != len(y.candidates):
                    kd.count_changes += 1
                for i, j, dist in match_candidates(x.candidates, y.candidates, match_m):
                    kd.matched += 1
                    pos.append(dist * 1e3)
                    ang.append(
                        quat_angle_deg(
                            x.candidates[i].pose_base.orientation,
                            y.candidates[j].pose_base.orientation,
                        )
                    )
                # identical = same leaves in the same places (timings always differ)
                same = same or (
                    len(x.candidates) == len(y.candidates)
                    and all(
                        c1.pose_base == c2.pose_base and c1.size_m == c2.size_m
                        for c1, c2 in zip(x.candidates, y.candidates, strict=True)
                    )
                )
            else:
                same = x == y
            if same:
                kd.identical += 1
            else:
                kd.different += 1
        kd.position_mm = _describe(pos)
        kd.angle_deg = _describe(ang)
        result.append(kd)
    return result


def diff_command(
    a: str, b: str, keys: list[str] | None, as_json: bool = False, match_m: float = 0.02
) -> int:
    notes: list[str] = []
    try:
        diffs = diff(a, b, keys, match_m, notes)
    except RecorderError as exc:
        print(f"leafbot mcap diff: {exc}", file=sys.stderr)
        return 2
    for note in notes:  # (a part of either that could not be read: the runs differ)
        print(f"leafbot mcap diff: warning: {note}", file=sys.stderr)
    same = all(d.same for d in diffs) and not notes
    if as_json:
        print(json.dumps([asdict(d) | {"same": d.same} for d in diffs], indent=2))
        return 0 if same else 1
    print(f"A: {a}\nB: {b}")
    print(
        f"{'key':<36}{'A':>7}{'B':>7}{'paired':>8}{'same':>7}{'differ':>8}"
        f"{'only A':>8}{'only B':>8}"
    )
    for d in diffs:
        print(
            f"{d.key:<36}{d.messages_a:>7}{d.messages_b:>7}{d.paired:>8}{d.identical:>7}"
            f"{d.different:>8}{d.only_a:>8}{d.only_b:>8}"
        )
        if d.candidates_a or d.candidates_b:
            line = (
                f"    candidates A {d.candidates_a}, B {d.candidates_b}, matched {d.matched} "
                f"within {match_m * 1e3:.0f} mm; frames with another count: {d.count_changes}"
            )
            print(line)
            if d.position_mm:
                p, q = d.position_mm, d.angle_deg
                print(
                    f"    position difference mm: mean {p['mean']:.2f}, p95 {p['p95']:.2f}, "
                    f"max {p['max']:.2f}; orientation deg: mean {q['mean']:.2f}, "
                    f"max {q['max']:.2f}"
                )
    print("no differences" if same else "the recordings differ")
    return 0 if same else 1
