"""What the container runs: the wheel built from this tree, installed into a clean venv outside
it, started as the Dockerfile's CMD starts it (``armm-server --host … --port … --config …``), then
/health and a move through the API. The package's own files (the dashboard, the camera rig, the
entry points, the simulators the daemon spawns) must all be in the wheel: nothing may be found
in the source tree by accident, the compiled step included (it must load from the wheel, beside
the pin and coal libraries it links against).

The venv reaches the third-party dependencies through a path file naming this venv's
site-packages (the machine may be offline); the project itself comes from the wheel alone.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import sysconfig
import time
import venv
from pathlib import Path

import httpx
import yaml

from tests.conftest import CONFIG, ROOT, free_port, own_room


def dependency_path_lines() -> list[str]:
    """A .pth file's lines that reach this venv's packages as its own .pth files do, without the
    editable install of the project (its finder maps the project's packages onto the source tree)."""
    deps = Path(sysconfig.get_paths()["purelib"])
    lines = [str(deps)]
    for pth in sorted(deps.glob("*.pth")):
        if pth.name.startswith(("_editable_skbc_armm", "__editable__.armm")):
            continue
        for line in pth.read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                lines.append(line if line.startswith(("import ", "import\t")) else str(deps / line))
    return lines


def test_the_wheel_installed_outside_the_tree_serves_and_moves_an_arm(tmp_path) -> None:
    built = tmp_path / "wheel"
    # (in the venv's build directory: the compiled step's objects from the install are reused)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", str(ROOT),
                    f"--config-settings=build-dir={ROOT / 'build' / '{wheel_tag}'}", "-w", str(built)], check=True,
                   cwd=tmp_path, capture_output=True, timeout=600)
    (wheel,) = built.glob("armm-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)  # ensurepip: offline
    python = env_dir / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    subprocess.run([str(python), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)],
                   check=True, capture_output=True, timeout=300)
    # its .pth files too (the robotics wheels put their modules in a prefix of their own), but the
    # editable install of this tree, whose finder would serve the project from here; the project
    # itself is found in this venv (checked next)
    (site / "zz_dependencies.pth").write_text("\n".join(dependency_path_lines()) + "\n")
    # (planner.cycle loads pinocchio and coal first: here their libraries are reached through the path
    # file, not through the extension's RUNPATH, which names the wheels' prefix beside it)
    probe = "import json, armm_server, web, simulators, planner.cycle, planner._cycle; " \
            "print(json.dumps([m.__file__ for m in (armm_server, web, simulators, planner._cycle)]))"
    where = subprocess.run([str(python), "-c", probe], check=True, capture_output=True, text=True,
                           cwd=tmp_path).stdout
    assert all(path.startswith(str(env_dir)) for path in json.loads(where)), where

    data = own_room(yaml.safe_load(CONFIG.read_text()))
    data["tracking"]["registration"]["store"] = None
    data["access"] = {"state_dir": str(tmp_path / "state")}
    data["simulation"]["tracker"] = {"model": "noise"}  # the camera rig's cost is not what this tests
    config = tmp_path / "config.yaml"
    config.write_text(yaml.safe_dump(data))
    port = free_port()
    log = tmp_path / "daemon.log"
    daemon = subprocess.Popen([str(env_dir / "bin" / "armm-server"), "--host", "127.0.0.1", "--port", str(port),
                               "--config", str(config)], cwd=tmp_path, stdout=log.open("w"), stderr=subprocess.STDOUT)
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 90
        while True:
            assert daemon.poll() is None, log.read_text()[-3000:]
            try:
                if httpx.get(base + "/health", timeout=2).status_code == 200 and \
                        httpx.get(base + "/ready", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(0.2)
        token = (tmp_path / "state" / "token").read_text().strip()
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=10) as client:
            assert "ARMM" in client.get("/").text  # the static files came with the wheel ...
            page = client.get("/").text
            modules = [*re.findall(r'"(\./node_modules/[^"]+)"', page),
                       "./node_modules/three/examples/jsm/controls/OrbitControls.js", "./view3d.js"]
            for module in modules:  # ... and the console's browser libraries its import map names
                if module.endswith("/"):
                    continue
                served = client.get(module[1:])
                assert served.status_code == 200 and len(served.content) > 1000, module
            assert client.post("/api/v1/control").status_code == 200
            moved = client.post("/api/v1/arms/ur5/target", json={"position_mm": [320.0, -260.0, 330.0],
                                                                 "rotvec_rad": [3.14159265, 0.0, 0.0]})
            assert moved.status_code == 202, moved.text
            deadline = time.monotonic() + 30
            while client.get("/api/v1/arms/ur5").json()["state"] != "reached":
                assert time.monotonic() < deadline, client.get("/api/v1/arms/ur5").json()
                time.sleep(0.2)
    finally:
        daemon.terminate()
        daemon.wait(30)
