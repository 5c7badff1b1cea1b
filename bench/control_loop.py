"""Control loops under load: deadline misses, the loop period's p99, the latency from a tracker
frame to the command that used it, per arm (SPEC §12; issue: wire protocols).

Starts ``armm-server`` in a child process (so the load generator does not share its event loop),
connects 20 telemetry WebSocket clients that read every frame, keeps both arms moving between
targets and polls the REST API, then reads the daemon's own loop diagnostics. One run per control
rate and per way of reaching the arms, in the same session so the variants compare as ratios:

- ``rtde``: the default run — real UR drivers over RTDE to simulated controllers the daemon
  serves on its own event loop (127.0.0.2/.3);
- ``rtde-apart``: the same drivers, the controllers simulated by ``armm-sim ur`` processes of
  their own (as real robots would be: they cost the daemon nothing);
- ``all-apart``: every device simulated by one ``armm-sim all`` process (both controllers, the
  NatNet tracker, the CiA 402 coil drive on python-can's ``udp_multicast`` bus, the CID's pty):
  the daemon runs only its drivers, as it would against the lab;
- ``sim``: the in-process simulated driver (no protocol), its model ticked on the event loop.

    python -m bench.control_loop [--seconds 60] [--clients 20] [--rates 500 125] [--variants rtde rtde-apart sim]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import websockets
import yaml

from bench.common import save

ROOT = Path(__file__).resolve().parent.parent
TARGETS = {
    "ur10": ([-300.0, 280.0, 420.0], [-250.0, -250.0, 380.0]),
    "ur5": ([320.0, -260.0, 330.0], [300.0, 250.0, 380.0]),
}
DOWN = [3.14159265, 0.0, 0.0]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def config_for(rate: int, variant: str) -> tuple[Path, list[list[str]]]:
    """The daemon's config for a variant, and the simulator processes it needs started first."""
    data = yaml.safe_load((ROOT / "config.yaml").read_text())
    apart: list[list[str]] = []
    for arm in data["arms"].values():
        arm["control_rate_hz"] = rate
        if variant == "sim":
            arm["driver"] = {"kind": "sim", "clock": "loop"}
        elif variant == "rtde-apart":
            apart.append([sys.executable, "-m", "simulators.cli", "ur", "--model", arm["model"], "--host",
                          arm["driver"]["host"], "--rate", str(rate), "--q0", *map(str, arm["initial_q_rad"])])
    if variant != "rtde":
        data["simulation"]["ur_arms"] = []
    path = Path(tempfile.mkdtemp()) / f"config-{rate}-{variant}.yaml"
    if variant == "all-apart":
        data["coil"]["driver"].update(interface="udp_multicast", channel="239.74.163.2")
        data["cid"]["driver"]["port"] = str(path.with_suffix(".cid"))
        data.pop("simulation")
        apart.append([sys.executable, "-m", "simulators.cli", "all", "--config", str(path)])
    path.write_text(yaml.safe_dump(data))
    return path, apart


async def reader(url: str, counts: list[int], index: int, stop: asyncio.Event) -> None:
    async with websockets.connect(url, max_size=None) as ws:
        while not stop.is_set():
            try:
                await asyncio.wait_for(ws.recv(), 1.0)
                counts[index] += 1
            except TimeoutError:
                continue


async def mover(client: httpx.AsyncClient, stop: asyncio.Event) -> int:
    sent = 0
    leg = 0
    while not stop.is_set():
        for name, (a, b) in TARGETS.items():
            position = a if leg % 2 == 0 else b
            response = await client.post(f"/api/v1/arms/{name}/target", json={"position_mm": position,
                                                                                 "rotvec_rad": DOWN})
            sent += response.status_code == 202
        leg += 1
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), 3.0)
    return sent


async def poller(client: httpx.AsyncClient, stop: asyncio.Event) -> int:
    polls = 0
    while not stop.is_set():
        await client.get("/api/v1/arms")
        polls += 1
        await asyncio.sleep(0.02)
    return polls


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def run(rate: int, variant: str, seconds: float, clients: int) -> dict:
    port = free_port()
    config, apart = config_for(rate, variant)
    simulators = [subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
                  for command in apart]
    for sim in simulators:
        assert sim.stdout is not None and "serving" in sim.stdout.readline()
    process = subprocess.Popen([sys.executable, "-m", "armm_server.cli", "--config", str(config),
                                "--port", str(port), "--log-level", "warning"], cwd=ROOT)
    base = f"http://127.0.0.1:{port}"
    try:
        async with httpx.AsyncClient(base_url=base, timeout=10) as client:
            for _ in range(200):
                try:
                    if (await client.get("/health")).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                await asyncio.sleep(0.05)
            stop = asyncio.Event()
            counts = [0] * clients
            readers = [asyncio.create_task(reader(f"ws://127.0.0.1:{port}/ws/telemetry", counts, i, stop))
                       for i in range(clients)]
            await asyncio.sleep(1.0)
            await client.post("/api/v1/diagnostics/loops/reset")
            cpu0, wall0 = cpu_seconds(process.pid), time.monotonic()
            sim_cpu0 = [cpu_seconds(sim.pid) for sim in simulators]
            move = asyncio.create_task(mover(client, stop))
            poll = asyncio.create_task(poller(client, stop))
            await asyncio.sleep(seconds)
            diagnostics = (await client.get("/api/v1/diagnostics/loops")).json()
            wall = time.monotonic() - wall0
            cpu = (cpu_seconds(process.pid) - cpu0) / wall
            sim_cpu = [(cpu_seconds(sim.pid) - c0) / wall for sim, c0 in zip(simulators, sim_cpu0, strict=True)]
            stop.set()
            targets_sent, polls = await move, await poll
            await asyncio.gather(*readers, return_exceptions=True)
    finally:
        process.send_signal(signal.SIGINT)
        process.wait(10)
        for sim in simulators:
            sim.send_signal(signal.SIGINT)
            try:
                sim.wait(10)
            except subprocess.TimeoutExpired:
                print(f"simulator {sim.args} did not stop on SIGINT; killed", file=sys.stderr)
                sim.kill()
                sim.wait(5)
    arms = {}
    for name, d in diagnostics["arms"].items():
        arms[name] = {"cycles": d["cycles"], "deadline_misses": d["deadline_misses"],
                      "skipped_samples": d["skipped_samples"], "late_periods": d["late_periods"],
                      "miss_rate": round(d["deadline_misses"] / max(d["cycles"], 1), 6),
                      "period_ms": d["period_ms"], "step_us": d["step_us"],
                      "frame_to_command_ms": d["frame_to_command_ms"],
                      "states_per_s": d["link"]["received_per_s"], "commands_per_s": d["link"]["sent_per_s"]}
    frames = sorted(counts)
    return {"rate_hz": rate, "variant": variant, "seconds": seconds, "telemetry_clients": clients, "arms": arms,
            "simulator_overruns": {k: v["overruns"] for k, v in diagnostics["simulators"].items()},
            "simulator_processes_cpu_share": [round(c, 3) for c in sim_cpu],
            "frames_per_client": {"min": frames[0], "max": frames[-1]} if frames else None,
            "targets_sent": targets_sent, "rest_polls": polls, "daemon_cpu_share_of_one_core": round(cpu, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--rates", type=int, nargs="+", default=[500, 125])
    parser.add_argument("--variants", nargs="+", default=["rtde", "rtde-apart", "sim"],
                        choices=["rtde", "rtde-apart", "all-apart", "sim"])
    args = parser.parse_args()
    runs = [asyncio.run(run(rate, variant, args.seconds, args.clients))
            for rate in args.rates for variant in args.variants]
    save("control_loop", {"runs": runs})


if __name__ == "__main__":
    main()
