"""Control loops under load: deadline misses and the loop period's p99 per arm (SPEC §12).

Starts ``armm-server`` on its embedded simulated hardware in a child process (so the load
generator does not share its event loop), connects 20 telemetry WebSocket clients that read every
frame, keeps both arms moving between targets and polls the REST API, then reads the daemon's own
loop diagnostics. Runs once per control rate (500 Hz e-Series, 125 Hz CB3) and simulator clock
(on the event loop, or in a thread) in the same session, so the variants compare as ratios.

    python -m bench.control_loop [--seconds 30] [--clients 20] [--rates 500 125] [--clocks loop thread]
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


def config_for(rate: int, clock: str) -> Path:
    data = yaml.safe_load((ROOT / "config.yaml").read_text())
    for arm in data["arms"].values():
        arm["control_rate_hz"] = rate
        arm["driver"]["clock"] = clock
    path = Path(tempfile.mkdtemp()) / f"config-{rate}-{clock}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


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


async def run(rate: int, clock: str, seconds: float, clients: int) -> dict:
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "armm_server.cli", "--config", str(config_for(rate, clock)),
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
            move = asyncio.create_task(mover(client, stop))
            poll = asyncio.create_task(poller(client, stop))
            await asyncio.sleep(seconds)
            diagnostics = (await client.get("/api/v1/diagnostics/loops")).json()
            cpu = (cpu_seconds(process.pid) - cpu0) / (time.monotonic() - wall0)
            stop.set()
            targets_sent, polls = await move, await poll
            await asyncio.gather(*readers, return_exceptions=True)
    finally:
        process.send_signal(signal.SIGINT)
        process.wait(10)
    arms = {}
    for name, d in diagnostics["arms"].items():
        arms[name] = {"cycles": d["cycles"], "deadline_misses": d["deadline_misses"],
                      "skipped_samples": d["skipped_samples"], "late_periods": d["late_periods"],
                      "miss_rate": round(d["deadline_misses"] / max(d["cycles"], 1), 6),
                      "period_ms": d["period_ms"], "step_us": d["step_us"]}
    frames = sorted(counts)
    return {"rate_hz": rate, "simulator_clock": clock, "seconds": seconds, "telemetry_clients": clients, "arms": arms,
            "simulator_overruns": {k: v["overruns"] for k, v in diagnostics["simulators"].items()},
            "frames_per_client": {"min": frames[0], "max": frames[-1]} if frames else None,
            "targets_sent": targets_sent, "rest_polls": polls, "daemon_cpu_share_of_one_core": round(cpu, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--rates", type=int, nargs="+", default=[500, 125])
    parser.add_argument("--clocks", nargs="+", default=["loop", "thread"], choices=["loop", "thread"])
    args = parser.parse_args()
    runs = [asyncio.run(run(rate, clock, args.seconds, args.clients)) for rate in args.rates for clock in args.clocks]
    save("control_loop", {"runs": runs})


if __name__ == "__main__":
    main()
