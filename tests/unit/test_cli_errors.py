"""What the `leafbot` command does with inputs a tool cannot use: one line, no traceback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from leafbot.cli import main
from leafbot.services.recorder.errors import UsageError
from leafbot.services.recorder.reading import parse_time


def test_a_file_a_tool_cannot_use_is_one_line_and_exit_1(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    depth = tmp_path / "frame.npz"
    np.savez(depth, depth_mm=np.zeros((48, 64), np.uint16),
             intrinsics=np.array([60.0, 60.0, 32.0, 24.0, 64, 48]))  # fmt: skip
    a_file = tmp_path / "not-a-folder"
    a_file.write_text("")
    assert main(["detect", str(depth), "--out", str(a_file)]) == 1
    err = capfd.readouterr().err
    assert err.startswith("leafbot: ") and "not-a-folder" in err and "Traceback" not in err


@pytest.mark.parametrize("text", ["nan", "inf", "-inf"])
def test_times_on_the_command_line_are_finite(text: str) -> None:
    with pytest.raises(UsageError, match="not a finite number"):
        parse_time(text, 0)
