"""config.yaml: the shipped file validates, bad values fail naming their key, the schema is published."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from armm_server.config import ArmmConfig, ConfigError, json_schema, load_config

ROOT = Path(__file__).resolve().parents[2]


def _write(tmp_path: Path, mutate) -> Path:
    data = yaml.safe_load((ROOT / "config.yaml").read_text())
    mutate(data)
    path = tmp_path / "config.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_shipped_configs_validate() -> None:
    config = load_config(ROOT / "config.yaml")
    assert set(config.arms) == {"ur10", "ur5"}
    assert config.arms["ur10"].model == "ur10" and config.arms["ur10"].tool.kind == "coil"
    assert config.arms["ur5"].tool.kind == "us_probe"
    assert config.workspace.radius_mm == 1300.0
    assert config.tracking.driver.kind == "natnet" and config.simulation.tracker is not None
    # the default run reaches both arms through their real drivers, at controllers it simulates
    assert {a.driver.kind for a in config.arms.values()} == {"ur"}
    assert config.simulation.ur_arms == ["ur10", "ur5"]
    lab = load_config(ROOT / "config.hardware.yaml")
    assert lab.simulation.ur_arms == [] and {a.driver.kind for a in lab.arms.values()} == {"ur"}
    assert not any(a.driver.host.startswith("127.") for a in lab.arms.values())  # type: ignore[union-attr]
    # the lab file differs from the default in the drivers and the simulation only
    default, hardware = config.model_dump(), lab.model_dump()
    for arm in ("ur10", "ur5"):
        for key in ("base", "tool", "joint_velocity_limits_rad_s", "model"):
            assert default["arms"][arm][key] == hardware["arms"][arm][key]


@pytest.mark.parametrize(
    ("mutate", "key"),
    [
        (lambda d: d["arms"]["ur10"].update(control_rate_hz=200), "arms.ur10.control_rate_hz"),
        (lambda d: d["arms"]["ur5"].update(bogus=1), "arms.ur5.bogus"),
        (lambda d: d["arms"]["ur5"]["driver"].update(kind="carrier-pigeon"), "arms.ur5.driver"),
        (lambda d: d["telemetry"].update(rate_hz=-5), "telemetry.rate_hz"),
        (lambda d: d["coil"].update(hard_limit_a=20), "coil.hard_limit_a"),
        (lambda d: d["workspace"].update(radius_mm=".nan"), "workspace.radius_mm"),
        (lambda d: d.pop("tracking"), "tracking"),
        (lambda d: d["arms"]["ur10"].update(joint_velocity_limits_rad_s=[3, 1, 1, 1, 1, 1]), "arms.ur10"),
        (lambda d: d["simulation"].update(ur_arms=["ur3"]), "'ur3', which is not an arm"),
        (lambda d: d["tracking"].update(driver={"kind": "sim"}), "needs tracking.driver kind 'natnet'"),
        (lambda d: d["arms"]["ur5"]["driver"].update(host="10.0.0.5"), "serves a loopback address"),
        (lambda d: d["arms"]["ur5"]["driver"].update(host="127.0.0.2"), "an address of its own"),
        (lambda d: d["control"]["realtime"].update(daemon_priority=80), "must be below the arm processes'"),
        (lambda d: d["tracking"].update(camera_rig_file="/nowhere/rig.yaml"), "tracking.camera_rig_file"),
    ],
)
def test_bad_config_names_the_key(tmp_path: Path, mutate, key: str) -> None:
    with pytest.raises(ConfigError) as error:
        load_config(_write(tmp_path, mutate))
    assert key in str(error.value)


def test_missing_file_is_reported(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")


def test_environment_overrides_the_file(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ARMM_TELEMETRY__RATE_HZ", "12.5")
    assert load_config(ROOT / "config.yaml").telemetry.rate_hz == 12.5


def test_published_schema_is_current() -> None:
    published = json.loads((ROOT / "config.schema.json").read_text())
    assert published == json.loads(json_schema()), "regenerate: armm-server --print-config-schema > config.schema.json"
    assert published == ArmmConfig.model_json_schema()
