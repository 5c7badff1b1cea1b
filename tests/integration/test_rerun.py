"""armm-replay: the planner re-run offline over a recording of the daemon steering both arms
around a breathing obstacle and past each other. The same planner gives the recorded commands
back; a changed gain is reported where it changes them."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import pytest

from armm_server.config import ArmmConfig
from armm_server.rerun_cli import main, recording_files
from planner.cycle import TRACK
from tests.conftest import config_with, lifespan_daemon, until
from tests.integration.test_api import DOWN
from tests.integration.test_avoidance_e2e import add_body


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A recording (arms and tracker topics) of the UR10 going round the breathing box towards its
    target while the UR5 moves beside it; its first file."""
    directory = tmp_path_factory.mktemp("recordings")
    config: ArmmConfig = config_with(recording={"directory": str(directory)})

    async def record() -> Path:
        async with lifespan_daemon(config) as (client, daemon):
            system = daemon.system
            await until(lambda: all(a.link()["state"] == "connected" for a in system.arms.values()), 30.0)
            await add_body(client, "OBS", [128, 337, 550],
                           motion={"kind": "sine", "axis": [0, 0, 1], "amplitude_mm": 5, "period_s": 2})
            assert (await client.post("/api/v1/objects", json={"label": "OBS", "body": "OBS", "kind": "dynamic",
                                                                "dims_mm": [160, 60, 300]})).status_code == 201
            started = await client.post("/api/v1/recordings", json={"name": "round", "topics": ["arms", "tracker"]})
            assert started.status_code == 201, started.text
            assert (await client.post("/api/v1/arms/ur10/target", json={"position_mm": [38, 450, 467],
                                                                         "rotvec_rad": DOWN})).status_code == 202
            assert (await client.post("/api/v1/arms/ur5/target", json={"position_mm": [350, -200, 350],
                                                                        "rotvec_rad": DOWN})).status_code == 202

            # 4 s of both arms stepping (≥ 1500 cycles each) near the box and each other: what the
            # re-run is judged on (whether the UR10 gets there in that time does not matter here)
            await asyncio.sleep(4.0)
            assert str(system.arms["ur10"].state) in ("moving", "reached", "stalled")
            stopped = await client.delete("/api/v1/recordings/round")
            assert stopped.status_code == 200 and stopped.json()["dropped"] == 0
            return Path(stopped.json()["files"][0]["path"])

    return asyncio.run(record())


def test_the_recorded_planner_gives_the_recorded_commands_back(recording: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "same.json"
    assert main([str(recording), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    ur10, ur5 = report["arms"]["ur10"], report["arms"]["ur5"]
    # most cycles compared: those whose world or other arm predate the recording are the only skips
    assert ur10["compared"] > 1000 and ur10["compared"] >= 0.95 * ur10["planned"], ur10
    assert ur5["compared"] > 1000, ur5
    for arm in (ur10, ur5):
        assert arm["differing"] == 0 and arm["qp_mismatches"] == 0, arm
        assert arm["max_difference_rad_s"] <= 1e-6
    assert report["differing"] == 0 and report["speed_x_real_time"] > 0
    assert "same: every compared command agrees" in capsys.readouterr().out


def test_the_python_reference_gives_the_compiled_step_s_commands_back(recording: Path, tmp_path: Path) -> None:
    """The daemon ran the compiled step; the Python reference, over the same recorded inputs,
    answers every cycle the same, to 1e-7 rad/s. (Most cycles agree to the last bit; a QP near a
    degenerate active set turns the two builds' rounding into up to ≈ 1e-9: a live recording
    holds a few such cycles, the seeded cases of test_cycle_backends.py none.)"""
    out = tmp_path / "python.json"
    assert main([str(recording), "--set", "planner.backend=python", "--tolerance", "1e-7", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["differing"] == 0
    for arm in report["arms"].values():
        assert arm["compared"] > 1000 and arm["differing"] == arm["qp_mismatches"] == arm["warm_up_differing"] == 0
        assert arm["max_difference_rad_s"] <= 1e-7, arm


def test_the_rerun_saw_what_the_loop_saw(recording: Path) -> None:
    """The recording went near the obstacle and the other arm: the QP's damper rows were active
    in the cycles compared (a re-run that agreed only in free space would prove little)."""
    from mcap.reader import make_reader

    with open(recording, "rb") as stream:
        cycles = [json.loads(m.data) for _, _, m in make_reader(stream).iter_messages(topics=["/arms/ur10/cycles"])]
    planned = [c for c in cycles if c["phase"] == TRACK]
    assert sum(1 for c in planned if c["rows"] > 0) > 100
    assert all(c["other_stamp_ns"] > 0 for c in planned[10:])  # the UR5's parts, in every step
    assert all(c["target_position_m"] is not None and len(c["target_rotation"]) == 9 for c in planned)


def test_a_changed_gain_is_reported_where_it_changes_the_commands(recording: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "changed.json"
    assert main([str(recording), "--set", "planner.attraction_speed_mm_s=125", "--json", str(out)]) == 1
    report = json.loads(out.read_text())
    ur10 = report["arms"]["ur10"]
    assert ur10["differing"] > 100 and ur10["max_difference_rad_s"] > 1e-3
    first = ur10["stretches"][0]
    assert first["cycles"] > 0 and first["first"]["recorded_qd_rad_s"] != first["first"]["replayed_qd_rad_s"]
    printed = capsys.readouterr().out
    assert "DIFFERENT" in printed and "ur10" in printed


def test_bad_input_is_refused_with_status_2(recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    junk = tmp_path / "junk-0001.mcap"
    junk.write_bytes(b"not an mcap file")
    assert main([str(junk)]) == 2
    assert main([str(tmp_path / "missing.mcap")]) == 2
    assert main([str(recording), "--set", "planner.no_such_gain=1"]) == 2
    assert main([str(recording), "--set", "planner.attraction_speed_mm_s=-5"]) == 2  # validated like config.yaml
    assert main([str(recording), "--arm", "ur3"]) == 2
    errors = capsys.readouterr().err
    assert "no setting planner.no_such_gain" in errors and "ur3" in errors


def test_the_installed_command_and_a_recordings_later_files(recording: Path, tmp_path: Path) -> None:
    later = recording.with_name(recording.name.replace("-0001", "-0002"))
    assert recording_files([recording]) == [recording]
    later.write_bytes(b"")
    try:
        assert recording_files([recording]) == [recording, later]
    finally:
        later.unlink()
    done = subprocess.run([sys.executable, "-m", "armm_server.rerun_cli", str(recording), "--arm", "ur5"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "ur5:" in done.stdout and "ur10:" not in done.stdout
