"""`leafbot arm fk` / `leafbot arm ik` as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.integration

HOME = "4.8047,2.9248,1.0020,4.2032,1.4458,1.3233"


def leafbot(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "leafbot", "arm", *args], capture_output=True, text=True, timeout=120
    )


def test_fk_of_home_is_the_facts_tool_position() -> None:
    r = leafbot("fk", "--joints", HOME, "--json")
    assert r.returncode == 0, r.stderr
    pose = json.loads(r.stdout)
    np.testing.assert_allclose(pose["position"], [0.213, -0.257, 0.507], atol=0.005)
    assert np.linalg.norm(pose["orientation"]) == pytest.approx(1.0)


def test_ik_round_trip_through_files(tmp_path: Path) -> None:
    joints = [[4.8047, 2.9248, 1.0020, 4.2032, 1.4458, 1.3233], [4.5, 3.1, 1.3, 4.0, 1.6, 1.0]]
    (tmp_path / "q.json").write_text(json.dumps(joints))
    fk = leafbot("fk", "--joints-file", str(tmp_path / "q.json"))
    assert fk.returncode == 0, fk.stderr
    poses = json.loads(fk.stdout)
    assert len(poses) == 2
    poses.append({"position": [3.0, 0.0, 0.5], "orientation": [0, 0, 0, 1]})  # out of reach
    poses.append({"position": [0.3, 0.0, 0.4], "orientation": [0, 0, 0, 3]})  # not unit
    (tmp_path / "p.json").write_text(json.dumps(poses))
    ik = leafbot("ik", "--poses-file", str(tmp_path / "p.json"))
    assert ik.returncode == 0, ik.stderr
    answers = json.loads(ik.stdout)
    assert len(answers) == 4
    for q, a in zip(joints, answers[:2], strict=True):
        back = leafbot("fk", "--joints", ",".join(str(v) for v in a["joints"]), "--json")
        want = leafbot("fk", "--joints", ",".join(str(v) for v in q), "--json")
        np.testing.assert_allclose(
            json.loads(back.stdout)["position"], json.loads(want.stdout)["position"], atol=0.002
        )
    assert answers[2] == {"joints": None, "reason": "out_of_reach"}
    assert answers[3]["joints"] is None and "unit quaternion" in answers[3]["reason"]


def test_bad_input_is_a_clear_error() -> None:
    r = leafbot("fk", "--joints", "1,2,3")
    assert r.returncode == 2 and "expected 6 numbers" in r.stderr
    r = leafbot("ik", "--position", "nan,0,0")
    assert r.returncode == 1 and "finite" in r.stdout
