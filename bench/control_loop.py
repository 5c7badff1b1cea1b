"""Control loops under load, per shape of the daemon.

Starts ``armm-server`` in a child process (so the load generator does not share its event loop)
and loads it as a lab would: 20 telemetry WebSocket clients that read every frame, REST polling of
the arms at 50 Hz, the UR5 moving between targets, the UR10 taken by a deflection every 5 s (a
≈ 40 ms plan, the coil pose, the current) — then reads the daemon's own loop diagnostics. In the
same session, one run per variant and control rate, so they compare as ratios:

- shape ``single`` (``control.arm_process: in_process``: both loops on the daemon's event loop)
  or ``per-arm`` (each arm's loop in a control process of its own, the default);
- ``rt`` or ``nort``: real-time scheduling of the arm processes (SCHED_FIFO, mlockall) or not;
- simulators ``child``: config.yaml's own room, as ``scripts/run`` starts it (the simulated devices
  in a child process of the daemon, each UR controller in a process of its own); ``in`` the
  daemon's process (embedded); or ``apart``: every device simulated by one ``armm-sim all``
  process (the coil drive on python-can's ``udp_multicast`` bus), so the daemon runs only its
  drivers, as against the lab's hardware.

With ``--obstacles N`` (default 6) that many static boxes are registered beside the arms' paths
before the load starts, so the steps have pairs to compute and rows to solve; ``--idle`` keeps the
arms still (telemetry clients and REST polling only).

Per run: deadline misses (a robot state with no fresh command before the next), the period's p99,
frame → command p50/p99, estop → stop command (20 estops at the end, from the request's arrival
to the stop written in the arm's loop), CPU per process (daemon, each arm process, simulators),
the daemon's event-loop lag, and the share of the machine's CPU time its hypervisor stole
meanwhile (this VM's neighbours: no priority here gets it back). Beside them, the machine's floor:
a bare loop of the same shape (a process of its own, 2 ms period, ≈ 200 µs of numpy work, at the
variant's priority) under the same load, and the fraction of its periods it overran.

    python -m bench.control_loop [--seconds 30] [--clients 20] [--rates 500 125] [--obstacles 6] [--idle]
                                 [--variants per-arm:nort:child per-arm:rt:apart single:nort:in ...]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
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


DAEMON_PRIORITY = 20
SIMULATED_CONTROLLER_PRIORITY = 85  # the arm loops' SCHED_FIFO priority is control.realtime.priority (80)
DEFAULT = "default"  # config.yaml as scripts/run starts it
VARIANTS = [DEFAULT, "per-arm:nort:child", "single:nort:in", "single:nort:apart", "per-arm:nort:in", "per-arm:rt:in",
            "per-arm:nort:apart", "per-arm:rt:apart"]
# boxes beside the arms' paths (corner marker, mm): near the UR5's between its two targets, near
# the UR10's at its start and on its way to a coil pose
OBSTACLES_MM = [(470.0, -120.0, 420.0), (470.0, 140.0, 460.0), (180.0, 20.0, 560.0), (-430.0, 300.0, 430.0),
                (-430.0, -300.0, 460.0), (-150.0, 420.0, 560.0), (600.0, 420.0, 300.0), (-650.0, 500.0, 300.0)]


def config_for(rate: int, variant: str) -> tuple[Path, list[list[str]]]:
    """The daemon's config for a variant ``shape:rt:sims`` (or ``default``: config.yaml's room),
    and the simulator processes it needs started first."""
    shape, rt, sims = ("per-arm", "config", "default") if variant == DEFAULT else variant.split(":")
    data = yaml.safe_load((ROOT / "config.yaml").read_text())
    data["tracking"]["registration"]["store"] = None
    for arm in data["arms"].values():
        arm["control_rate_hz"] = rate
    # rt: the arm processes at SCHED_FIFO 80 and, with the simulators apart, the daemon's loop at 20
    # (below them), as config.hardware.yaml asks; nort: every process of the daemon at normal priority
    daemon_priority = DAEMON_PRIORITY if rt == "rt" and sims == "apart" else 0
    if variant != DEFAULT:  # (the default room: config.yaml's own control section)
        data["control"] = {"arm_process": "in_process" if shape == "single" else "separate",
                           "realtime": {"enabled": rt == "rt", "daemon_priority": daemon_priority}}
    if sims == "child":  # each simulated controller at normal priority or at SCHED_FIFO, as the variant's arms
        data["simulation"]["ur_process"] = True
        data["simulation"]["ur_realtime_priority"] = SIMULATED_CONTROLLER_PRIORITY if rt == "rt" else 0
    apart: list[list[str]] = []
    path = Path(tempfile.mkdtemp()) / f"config-{rate}-{variant.replace(':', '-')}.yaml"
    # its own tokens (the first start's operator token is read from there) and audit log; as many
    # telemetry sockets on that one token as the run opens
    data["access"] = {"state_dir": str(path.parent / "state"), "websocket_clients_per_token": 1000}
    from armm_server.access.roles import Role
    from armm_server.access.tokens import TokenStore

    engineer = TokenStore(path.parent / "state" / "tokens.json").create("bench-engineer", Role.parse("engineer"))
    (path.parent / "engineer-token").write_text(engineer)
    if sims == "in":  # every simulator on the daemon's own event loop, the coil on the in-process bus
        data["simulation"]["process"] = "in_daemon"
        data["coil"]["driver"].update(interface="virtual", channel="armm-coil")
    if sims == "apart":
        data["coil"]["driver"].update(interface="udp_multicast", channel="239.74.163.2")
        data["cid"]["driver"]["port"] = str(path.with_suffix(".cid"))
        data.pop("simulation")
        # with rt, the simulated UR controllers tick at SCHED_FIFO too (above the arm loops), as a real
        # controller's loop is real-time on a box of its own: their jitter is then not the daemon's
        priority = ["--ur-realtime-priority", str(SIMULATED_CONTROLLER_PRIORITY)] if rt == "rt" else []
        apart.append([sys.executable, "-m", "simulators.cli", "all", "--config", str(path), *priority])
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
    """The UR5 between two targets (the UR10 is the deflector's)."""
    sent = 0
    leg = 0
    while not stop.is_set():
        for name, (a, b) in TARGETS.items():
            if name != "ur5":
                continue
            position = a if leg % 2 == 0 else b
            response = await client.post(f"/api/v1/arms/{name}/target", json={"position_mm": position,
                                                                                 "rotvec_rad": DOWN})
            sent += response.status_code == 202
        leg += 1
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), 3.0)
    return sent


async def deflector(client: httpx.AsyncClient, stop: asyncio.Event) -> dict[int, int]:
    """A deflection every 5 s, alternating ±20°: the plan, the UR10 to the coil pose, the current."""
    statuses: dict[int, int] = {}
    k = 0
    while not stop.is_set():
        response = await client.post("/api/v1/catheter/deflect", json={"angle_deg": 20.0 if k % 2 == 0 else -20.0})
        statuses[response.status_code] = statuses.get(response.status_code, 0) + 1
        k += 1
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), 5.0)
    return statuses


async def estops(client: httpx.AsyncClient, count: int) -> list[float]:
    """Estop and reset ``count`` times; the HTTP round trips (ms). The arms measure their own share."""
    trips = []
    for _ in range(count):
        t = time.perf_counter()
        await client.post("/api/v1/estop")
        trips.append((time.perf_counter() - t) * 1e3)
        await asyncio.sleep(0.1)
        await client.post("/api/v1/estop/reset")
        await asyncio.sleep(0.05)
    return trips


async def poller(client: httpx.AsyncClient, stop: asyncio.Event) -> int:
    polls = 0
    while not stop.is_set():
        await client.get("/api/v1/arms")
        polls += 1
        await asyncio.sleep(0.02)
    return polls


def machine_ticks() -> tuple[int, int]:
    """(all, stolen) CPU time of the machine so far, in clock ticks (/proc/stat): on a VM, time the
    hypervisor gave this machine's CPUs to others, which no priority here gets back."""
    fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    return sum(fields[:8]), fields[7]


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (its children's children too), from /proc."""
    out, frontier = [], [pid]
    while frontier:
        parent = frontier.pop()
        for task in Path(f"/proc/{parent}/task").glob("*"):
            try:
                kids = [int(k) for k in (task / "children").read_text().split()]
            except OSError:
                continue
            out += kids
            frontier += kids
    return out


def command_of(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def add_obstacles(client: httpx.AsyncClient, count: int) -> int:
    """``count`` simulated boxes beside the arms' paths, each registered as a static obstacle."""
    made = 0
    for k, position in enumerate(OBSTACLES_MM[:count]):
        name = f"OBS{k}"
        (await client.post("/api/v1/sim/bodies", json={"name": name, "position_mm": list(position)})).raise_for_status()
        for _ in range(100):  # until the tracker has it
            answer = await client.post("/api/v1/objects", json={"label": name, "body": name, "kind": "static",
                                                                 "dims_mm": [80, 60, 200]})
            if answer.status_code not in (404, 409):
                break
            await asyncio.sleep(0.1)
        answer.raise_for_status()
        made += 1
    return made


async def run(rate: int, variant: str, seconds: float, clients: int, floor: bool = False, obstacles: int = 6,
              idle: bool = False) -> dict:
    """One variant under load; with ``floor``, the bare loop (bench/floor_loop.py) runs beside it
    at the variant's priority and the arms stay still (the deflector and mover are off); ``idle``:
    the arms still, without the floor's loop."""
    port = free_port()
    config, apart = config_for(rate, variant)
    simulators = [subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
                  for command in apart]
    for sim in simulators:
        assert sim.stdout is not None and "serving" in sim.stdout.readline()
    process = subprocess.Popen([sys.executable, "-m", "armm_server.cli", "--config", str(config),
                                "--port", str(port), "--log-level", "warning"], cwd=ROOT)
    base = f"http://127.0.0.1:{port}"
    floor_result = None
    try:
        async with httpx.AsyncClient(base_url=base, timeout=10) as client:
            for _ in range(1200):
                try:
                    if (await client.get("/ready")).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                await asyncio.sleep(0.05)
            else:
                raise RuntimeError(f"{variant}: the daemon was not ready in 60 s")
            token = (config.parent / "engineer-token").read_text().strip()
            client.headers["Authorization"] = f"Bearer {token}"
            (await client.post("/api/v1/control")).raise_for_status()  # motion needs the control lease
            registered = await add_obstacles(client, obstacles) if obstacles and ":apart" not in variant else 0
            arm_pids = {a["name"]: a["process"].get("pid") for a in (await client.get("/api/v1/arms")).json()
                        if a["process"]["mode"] == "process"}
            stop = asyncio.Event()
            counts = [0] * clients
            url = f"ws://127.0.0.1:{port}/ws/telemetry?token={token}"
            readers = [asyncio.create_task(reader(url, counts, i, stop))
                       for i in range(clients)]
            await asyncio.sleep(1.0)
            await client.post("/api/v1/diagnostics/loops/reset")
            pids = {"daemon": process.pid, **{f"arm:{n}": p for n, p in arm_pids.items()},
                    **{f"simulators:{i}": sim.pid for i, sim in enumerate(simulators)}}
            for child in descendants(process.pid):  # the daemon's own simulation and its UR controllers
                command = command_of(child)
                if "simulators.remote" in command:
                    pids["simulation"] = child
                elif "simulators.ur_process" in command:
                    pids[f"simulated:{json.loads(command[command.index('{'):])['spec']['name']}"] = child
            cpu0, wall0 = {k: cpu_seconds(p) for k, p in pids.items()}, time.monotonic()
            ticks0 = machine_ticks()
            tasks = [asyncio.create_task(poller(client, stop))]
            floor_process = None
            if floor:
                priority = "80" if ":rt:" in variant else "0"
                floor_process = await asyncio.create_subprocess_exec(
                    sys.executable, "-m", "bench.floor_loop", "--seconds", str(seconds), "--fifo", priority,
                    cwd=ROOT, stdout=asyncio.subprocess.PIPE)
            elif not idle:
                tasks += [asyncio.create_task(mover(client, stop)), asyncio.create_task(deflector(client, stop))]
            await asyncio.sleep(seconds)
            diagnostics = (await client.get("/api/v1/diagnostics/loops")).json()
            wall = time.monotonic() - wall0
            cpu = {k: round((cpu_seconds(p) - cpu0[k]) / wall, 3) for k, p in pids.items()}
            ticks = machine_ticks()
            stolen = (ticks[1] - ticks0[1]) / max(ticks[0] - ticks0[0], 1)
            stop.set()
            results = await asyncio.gather(*tasks)
            if floor_process is not None:
                out, _ = await floor_process.communicate()
                floor_result = json.loads(out.decode().strip().splitlines()[-1])
            trips = await estops(client, 20)
            stops = (await client.get("/api/v1/diagnostics/loops")).json()["arms"]
            await asyncio.gather(*readers, return_exceptions=True)
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(20)
        except subprocess.TimeoutExpired:  # a daemon that does not shut down is a finding, not a stray
            print(f"{variant} at {rate} Hz: the daemon did not exit 20 s after SIGINT; killed", file=sys.stderr)
            process.kill()
            process.wait()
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
        states = d["cycles"] + d["skipped_samples"]  # every state that arrived
        expected = d["cycles"] + d["robot_missed_periods"]  # every controller period, by its clock
        arms[name] = {"cycles": d["cycles"], "deadline_misses": d["deadline_misses"],
                      "skipped_samples": d["skipped_samples"], "answered_late": d["answered_late"],
                      "late_periods": d["late_periods"], "robot_missed_periods": d["robot_missed_periods"],
                      "miss_rate": round(d["deadline_misses"] / max(states, 1), 6),
                      "robot_state_share": round(states / max(expected, 1), 4),
                      "period_ms": d.get("period_ms"), "step_us": d.get("step_us"),
                      "frame_to_command_ms": d["frame_to_command_ms"],
                      "estop_to_stop_ms": stops[name]["estop_to_stop_ms"],
                      "realtime": (d["process"]["realtime"] or {}).get("policy"),
                      "states_per_s": d["link"]["received_per_s"], "commands_per_s": d["link"]["sent_per_s"]}
    frames = sorted(counts)
    out = {"rate_hz": rate, "variant": variant + (":idle" if idle else ""), "seconds": seconds,
           "telemetry_clients": clients, "obstacles": registered, "arms": arms,
           "event_loop_lag_ms": diagnostics["event_loop_lag_ms"],
           "simulator_overruns": {k: v["overruns"] for k, v in diagnostics["simulators"].items()},
           "cpu_share_of_one_core": cpu, "machine_cpu_stolen_share": round(stolen, 4),
           "frames_per_client": {"min": frames[0], "max": frames[-1]} if frames else None,
           "rest_polls": results[0], "estop_http_round_trip_ms": {
               "p50": round(float(np.percentile(trips, 50)), 3), "p99": round(float(np.percentile(trips, 99)), 3)}}
    if floor:
        out["floor"] = floor_result
    elif not idle:
        out["targets_sent"], out["deflections"] = results[1], results[2]
    return out


def table(runs: list[dict]) -> str:
    """The benchmarks page's table (docs/benchmarks.md): one row per run."""
    lines = ["| rate | variant | arm | misses | states sent by the robot | period p99 ms | frame→cmd p50/p99 ms | "
             "estop→stop p99 ms | CPU daemon / arm / sim | loop lag p99 ms | CPU stolen |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        stolen = f"{100 * r.get('machine_cpu_stolen_share', 0.0):.1f} %"
        if "floor" in r:
            f = r["floor"]
            lines.append(f"| {r['rate_hz']} | floor ({f['policy']}) | bare loop | {100 * f['overrun_rate']:.3f} % "
                         f"| | | | | | | {stolen} |")
            continue
        for name, a in r["arms"].items():
            f2c = a["frame_to_command_ms"] or {}
            stop = a["estop_to_stop_ms"] or {}
            cpu = r["cpu_share_of_one_core"]
            sims = [v for k, v in cpu.items() if k.startswith("sim")]
            lines.append(f"| {r['rate_hz']} | {r['variant']} | {name} | {100 * a['miss_rate']:.3f} % | "
                         f"{100 * a['robot_state_share']:.0f} % | "
                         f"{(a['period_ms'] or {}).get('p99')} | {f2c.get('p50')} / {f2c.get('p99')} | "
                         f"{stop.get('p99')} | {cpu['daemon']} / {cpu.get('arm:' + name, '—')} / "
                         f"{round(sum(sims), 2) if sims else 'in daemon'} | "
                         f"{r['event_loop_lag_ms']['p99']} | {stolen} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--clients", type=int, default=20)
    parser.add_argument("--rates", type=int, nargs="+", default=[500, 125])
    parser.add_argument("--variants", nargs="+", default=VARIANTS)
    parser.add_argument("--no-floor", action="store_true", help="skip the bare-loop floor runs")
    parser.add_argument("--obstacles", type=int, default=6, help="static boxes beside the arms' paths (simulated "
                                                                 "rooms: not with the simulators apart)")
    parser.add_argument("--idle", action="store_true", help="also a run of each variant with the arms still")
    args = parser.parse_args()
    runs = []
    for rate in args.rates:
        for variant in args.variants:
            for idle in (False, True) if args.idle else (False,):
                runs.append(asyncio.run(run(rate, variant, args.seconds, args.clients, obstacles=args.obstacles,
                                            idle=idle)))
                print(table(runs[-1:]).splitlines()[-1], flush=True)
    if not args.no_floor:
        for variant in ("per-arm:nort:apart", "per-arm:rt:apart"):
            runs.append(asyncio.run(run(500, variant, args.seconds, args.clients, floor=True)))
            print(table(runs[-1:]).splitlines()[-1], flush=True)
    print(table(runs))
    save("control_loop", {"runs": runs})


if __name__ == "__main__":
    main()
