"""The demo's services get the configuration the demo reports: its --config file, its
--robot and its --set values, then the demo's own settings."""

from __future__ import annotations

from pathlib import Path

from leafbot.cli import build_parser, load_config
from leafbot.demo import Cluster, demo_config


def test_every_service_loads_the_demos_config_file_robot_and_overrides(tmp_path: Path) -> None:
    toml = tmp_path / "field.toml"
    toml.write_text("[arm]\nretreat_back_m = 0.05\n\n[cutter]\nstatus_rate_hz = 12.5\n")
    args = build_parser().parse_args(
        ["demo", "--config", str(toml), "--robot", "r2", "--set", "perception.method=paper"]
    )
    cfg, overrides = demo_config(args, tmp_path / "run", "tcp/127.0.0.1:7999")
    config_file = str(toml.resolve())
    cluster = Cluster(overrides, tmp_path / "logs", config_file=config_file)
    cmd = cluster.command("arm")
    assert cmd[cmd.index("arm") + 1 :][:2] == ["--config", config_file]
    # the service's own parser and loader, on the command line the demo starts it with
    service = load_config(build_parser().parse_args(cmd[cmd.index("arm") :]))
    for c in (cfg, service):
        assert c.robot == "r2"
        assert c.arm.retreat_back_m == 0.05 and c.cutter.status_rate_hz == 12.5
        assert c.perception.method == "paper"
    assert service.zenoh.connect == ["tcp/127.0.0.1:7999"] and service.zenoh.mode == "client"
    assert service.camera.rate_hz == cfg.camera.rate_hz == 10.0  # the demo's own default


def test_without_a_config_file_or_robot_the_services_get_the_defaults(tmp_path: Path) -> None:
    args = build_parser().parse_args(["demo"])
    cfg, overrides = demo_config(args, tmp_path / "run", "tcp/127.0.0.1:7999")
    cmd = Cluster(overrides, tmp_path / "logs").command("cutter")
    assert "--config" not in cmd
    service = load_config(build_parser().parse_args(cmd[cmd.index("cutter") :]))
    assert service.robot == cfg.robot


def test_the_demos_own_defaults_give_way_to_the_users_configuration(tmp_path: Path) -> None:
    def loaded(*argv: str) -> tuple[float, float]:
        cfg, _ = demo_config(build_parser().parse_args(["demo", *argv]), tmp_path, "x")
        return cfg.camera.rate_hz, cfg.sim.time_scale

    assert loaded() == (10.0, 5.0)  # the demo's: 10 Hz, 5 times real time
    toml = tmp_path / "fast.toml"
    toml.write_text("[camera]\nrate_hz = 25.0\n\n[sim]\ntime_scale = 20.0\n")
    assert loaded("--config", str(toml)) == (25.0, 20.0)
    assert loaded("--config", str(toml), "--time-scale", "2") == (25.0, 2.0)
    assert loaded("--set", "camera.rate_hz=15") == (15.0, 5.0)
