from __future__ import annotations

from pathlib import Path

import pytest

from leafbot import config


def test_defaults_load_and_validate() -> None:
    cfg = config.load(environ={})
    assert cfg.robot == "r1"
    assert cfg.camera.width == 848
    assert cfg.zenoh.multicast_scouting is False


def test_precedence_file_env_set(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('[arm]\nspeed = "driver_default"\n[world]\nseed = 3\n')
    cfg = config.load(
        f,
        ["world.seed=9"],
        environ={"LEAFBOT_WORLD__SEED": "5", "LEAFBOT_SIM__TIME_SCALE": "4"},
    )
    assert cfg.arm.speed == "driver_default"  # file
    assert cfg.sim.time_scale == 4.0  # environment
    assert cfg.world.seed == 9  # --set wins


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("arm.speed=fast", r"arm\.speed"),
        ("arm.sped=1", "unknown field `sped`"),
        ("world.seed=-1", r"world\.seed"),
        ("sim.time_scale=0", r"sim\.time_scale"),
        ("noequals", "expected key=value"),
        ('robot="a/b"', r"\$\.robot"),  # a robot id is one key level: no '/', '*', '#'
        ('robot="r*"', r"\$\.robot"),
    ],
)
def test_bad_values_name_the_key(override: str, message: str) -> None:
    with pytest.raises(config.ConfigError, match=message):
        config.load(overrides=[override], environ={})


def test_bad_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[arm\n")
    with pytest.raises(config.ConfigError, match="not valid TOML"):
        config.load(bad, environ={})
    with pytest.raises(config.ConfigError, match="does not exist"):
        config.load(tmp_path / "missing.toml", environ={})
    with pytest.raises(config.ConfigError, match=r"cannot be read: .*Is a directory"):
        config.load(tmp_path, environ={})
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xd0\xff\x00 not text")
    with pytest.raises(config.ConfigError, match="not valid TOML"):
        config.load(binary, environ={})


def test_perception_params_follow_the_method() -> None:
    """The robot's default-method parameters (the plane split and the stray regions off)
    and the paper's retune reach the detector the service builds; `--set` reaches them
    too."""
    from leafbot.services.perception.service import make_detector

    cfg = config.load(environ={})
    assert cfg.perception.params() == {"plane_split_deg": 0.0, "stray_regions": False}
    robot = make_detector("default", cfg.perception.params()).params
    assert robot.plane_split_deg == 0.0 and robot.stray_regions is False
    on = config.load(overrides=["perception.default.plane_split_deg=25"], environ={})
    assert on.perception.params()["plane_split_deg"] == 25
    paper = config.load(
        overrides=["perception.method=paper", "perception.paper.eps_m=0.02"], environ={}
    )
    assert paper.perception.params() == {"eps_m": 0.02}


@pytest.mark.parametrize(
    ("sets", "message"),
    [
        (
            ["perception.default.bogus=1"],
            "perception.default: unknown LeafSegParams keys ['bogus']",
        ),
        (
            ["perception.method=paper", "perception.paper.eps_mm=5"],
            "perception.paper: unknown PaperParams keys ['eps_mm']",
        ),
        # the method not chosen is checked too (a switch to it would fail later)
        (["perception.paper.eps_mm=5"], "perception.paper: unknown PaperParams keys ['eps_mm']"),
    ],
)
def test_unknown_detector_parameters_stop_perception_before_it_opens_a_session(
    sets: list[str], message: str, capfd: pytest.CaptureFixture[str]
) -> None:
    from leafbot.cli import main

    args = [a for s in sets for a in ("--set", s)]
    # (nothing listens on port 1: had it tried to open its session, it would say so)
    assert main(["perception", *args, "--connect", "tcp/127.0.0.1:1"]) == 2
    err = capfd.readouterr().err
    assert message in err and "zenoh session" not in err
    assert main(["config", *args]) == 2  # `leafbot config` checks them too
    assert message in capfd.readouterr().err


def test_a_serial_cutter_without_a_port_stops_before_it_opens_a_session(
    capfd: pytest.CaptureFixture[str],
) -> None:
    from leafbot.cli import main

    assert main(["cutter", "--set", "cutter.backend=serial", "--connect", "tcp/127.0.0.1:1"]) == 2
    err = capfd.readouterr().err
    assert "cutter.port: the serial backend needs a port" in err and "zenoh session" not in err
