"""The daemon under authenticated load.

Starts ``armm-server`` in a child process on config.yaml's simulated hardware, with its own
state directory, and makes engineer, operator and viewer tokens there. Then, in one session:

1. **no load**: both arms move between targets for ``--quiet-seconds``; the control loops'
   deadline misses are read from the daemon's own diagnostics;
2. **load**: the same motion, plus ``--clients`` telemetry WebSocket clients that read every frame
   and ``--rate`` authenticated REST requests a second for ``--seconds``: reads of every kind by
   viewers, the operator's presence renewals and targets, and a refused command now and then (a
   target beyond the workspace: a 422, audited like any other).

Reported: REST latency p50/p99/max per kind, the errors (any answer that is not the one expected;
goal 0), the misses beside the no-load figure, audit rows written per second and the audit log's
growth per hour of such use, and the stolen CPU share of the machine meanwhile.

    python -m bench.load [--seconds 60] [--quiet-seconds 20] [--clients 100] [--rate 200]
                         [--control-rate 500|125] [--url URL --token TOKEN]

``--url`` loads a daemon that is already running (on another machine, say, so that the load's
own CPU is not taken from the daemon's), with one token for every request (``--token`` or
``ARMM_TOKEN``; an operator's at least, and it takes the control lease). The bench then **moves
both arms** of that daemon: only ever against simulated hardware. The audit log's rows a second
come from the sequence numbers of the answers; its size only from a daemon the bench started.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import multiprocessing
import os
import sqlite3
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
from bench.control_loop import DOWN, TARGETS, cpu_seconds, free_port, machine_ticks

ROOT = Path(__file__).resolve().parent.parent
READS = ["/api/v1/arms", "/api/v1/arms/ur10", "/api/v1/world", "/api/v1/catheter", "/api/v1/control",
         "/api/v1/safety", "/api/v1/events", "/api/v1/objects"]  # events: since the last seen, as a console polls


def prepare(tmp: Path, control_rate_hz: int) -> tuple[Path, dict[str, str]]:
    data = yaml.safe_load((ROOT / "config.yaml").read_text())
    for arm in data["arms"].values():
        arm["control_rate_hz"] = control_rate_hz
    data["tracking"]["registration"]["store"] = None
    # the tracker by its noise model, as the suites run it: the camera rig's reconstruction takes
    # ≈ 0.6 of a core at 120 Hz, which on a 2-core host leaves the arm loops short before any load
    data["simulation"]["tracker"] = {"model": "noise"}
    data["access"] = {"state_dir": str(tmp / "state"), "websocket_clients_per_token": 1000,
                      "websocket_clients_total": 1000}
    path = tmp / "config.yaml"
    path.write_text(yaml.safe_dump(data))
    sys.path.insert(0, str(ROOT))
    from armm_server.access.roles import Role
    from armm_server.access.tokens import TokenStore

    store = TokenStore(tmp / "state" / "tokens.json")
    tokens = {role.name: store.create(f"bench-{role.name}", role) for role in Role}
    return path, tokens


async def _read(url: str, counts: list[int], index: int) -> None:
    async with websockets.connect(url, max_size=None, open_timeout=60) as ws:
        async for _ in ws:
            counts[index] += 1


def readers_main(url: str, clients: int, seconds: float, results: multiprocessing.Queue) -> None:
    """The telemetry clients, in a process of their own (one Python process cannot read 3000
    frames a second and send 200 requests a second as well): frames each received in ``seconds``
    after a warm-up."""

    async def main() -> None:
        counts = [0] * clients
        tasks = [asyncio.create_task(_read(url, counts, i)) for i in range(clients)]
        await asyncio.sleep(3.0)
        before = sum(counts)
        results.put("started")
        await asyncio.sleep(seconds)
        results.put((sum(counts) - before) / clients / seconds)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    asyncio.run(main())


async def mover(client: httpx.AsyncClient, stop: asyncio.Event) -> int:
    """Both arms between their two targets, every 3 s."""
    sent = 0
    for leg in itertools.count():
        for name, (a, b) in TARGETS.items():
            response = await client.post(f"/api/v1/arms/{name}/target",
                                         json={"position_mm": a if leg % 2 == 0 else b, "rotvec_rad": DOWN})
            sent += response.status_code == 202
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), 3.0)
        if stop.is_set():
            return sent
    return sent


async def request_load(base: str, tokens: dict[str, str], rate: float, seconds: float) -> dict:
    """``rate`` requests a second, open loop (each on its own schedule, however long the last took)."""
    latencies: dict[str, list[float]] = {"read": [], "presence": [], "refused target": []}
    errors: dict[str, int] = {}
    viewer = {"Authorization": f"Bearer {tokens['viewer']}"}
    operator = {"Authorization": f"Bearer {tokens['engineer']}"}  # the lease holder (the mover's token)
    limits = httpx.Limits(max_connections=64, max_keepalive_connections=64)
    pending = [0]
    last_event = [0]
    in_flight = asyncio.Semaphore(64)  # as many as the pool's connections: httpcore's queue is O(n²) beyond
    async with httpx.AsyncClient(base_url=base, timeout=30, limits=limits) as client:
        async def one(k: int, scheduled: float) -> None:
            if k % 20 == 0:
                kind, call = "presence", client.post("/api/v1/control", headers=operator)
                expected = 200
            elif k % 50 == 1:
                kind = "refused target"
                call = client.post("/api/v1/arms/ur5/target", headers=operator,
                                   json={"position_mm": [5000.0, 0.0, 0.0], "rotvec_rad": DOWN})
                expected = 422
            else:
                path = READS[k % len(READS)]
                if path == "/api/v1/events":
                    path += f"?since={last_event[0]}"
                kind, call, expected = "read", client.get(path, headers=viewer), 200
            async with in_flight:
                try:
                    response = await call
                    status = response.status_code
                    if status == 200 and "events" in str(response.url):
                        last_event[0] = max(last_event[0], response.json()["last_seq"])
                except httpx.HTTPError as error:
                    status = type(error).__name__
            # from when it was due (open loop): a request that waited for a free connection waited
            latencies[kind].append((time.perf_counter() - scheduled) * 1e3)
            pending[0] -= 1
            if status != expected:
                errors[f"{kind}: {status}"] = errors.get(f"{kind}: {status}", 0) + 1

        tasks: list[asyncio.Task] = []
        start = time.perf_counter()
        for k in range(int(rate * seconds)):
            due = start + k / rate
            delay = due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            if pending[0] >= 1000:  # the daemon fell 5 s behind: not sent
                errors["not sent: 1000 requests waiting"] = errors.get("not sent: 1000 requests waiting", 0) + 1
                continue
            pending[0] += 1
            tasks.append(asyncio.create_task(one(k, due)))
        await asyncio.gather(*tasks)
        achieved = len(tasks) / (time.perf_counter() - start)

    def summary(samples: list[float]) -> dict:
        if not samples:
            return {"n": 0}
        a = np.asarray(samples)
        return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 2),
                "p99_ms": round(float(np.percentile(a, 99)), 2), "max_ms": round(float(a.max()), 2)}

    return {"requests_per_s": round(achieved, 1), "latency": {k: summary(v) for k, v in latencies.items()},
            "all": summary([x for v in latencies.values() for x in v]), "errors": errors,
            "error_count": sum(errors.values())}


def children(pid: int) -> list[int]:
    """The daemon's child processes (arm processes, the simulation, the planning worker)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError):
                if int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(entry.name))
    return out


def misses(diagnostics: dict) -> dict:
    out = {}
    for name, d in diagnostics["arms"].items():
        states = d["cycles"] + d["skipped_samples"]
        out[name] = {"states": states, "deadline_misses": d["deadline_misses"],
                     "miss_rate": round(d["deadline_misses"] / max(states, 1), 6)}
    return out


def audit_bytes(db: Path) -> int:
    """The log's own size: its write-ahead log checkpointed into it first (the WAL file is reused
    in place, a few MB at most, and would read as growth)."""
    with contextlib.closing(sqlite3.connect(db)) as checkpoint:
        checkpoint.execute("PRAGMA wal_checkpoint(PASSIVE)")
    return db.stat().st_size


def stolen_share(before: tuple[int, int]) -> float:
    after = machine_ticks()
    return round((after[1] - before[1]) / max(after[0] - before[0], 1), 4)


def start_daemon(control_rate_hz: int) -> tuple[subprocess.Popen, str, dict[str, str], Path]:
    """``armm-server`` on config.yaml's simulated hardware in a state directory of its own."""
    tmp = Path(tempfile.mkdtemp(prefix="armm-load-"))
    config, tokens = prepare(tmp, control_rate_hz)
    port = free_port()
    daemon = subprocess.Popen([sys.executable, "-m", "armm_server.cli", "--config", str(config), "--port", str(port),
                               "--log-level", "warning"], cwd=ROOT, stdout=subprocess.DEVNULL)
    return daemon, f"http://127.0.0.1:{port}", tokens, tmp / "state" / "audit.db"


async def wait_ready(client: httpx.AsyncClient, seconds: float = 60.0) -> None:
    """Until the daemon's /ready is 200 (its devices connected), or a RuntimeError."""
    for _ in range(int(seconds / 0.05)):
        with contextlib.suppress(httpx.TransportError):
            if (await client.get("/ready")).status_code == 200:
                return
        await asyncio.sleep(0.05)
    raise RuntimeError(f"the daemon was not ready in {seconds:g} s")


def audit_seq(response: httpx.Response) -> int | None:
    seq = response.headers.get("x-armm-audit-seq")
    return None if seq is None else int(seq)


async def run(args: argparse.Namespace) -> dict:
    if args.url:
        if not args.token:
            raise SystemExit("--url needs a token: --token or ARMM_TOKEN (an operator's or an engineer's)")
        daemon, base, db = None, args.url.rstrip("/"), None
        tokens = {"viewer": args.token, "operator": args.token, "engineer": args.token}
    else:
        daemon, base, tokens, db = start_daemon(args.control_rate)
    try:
        headers = {"Authorization": f"Bearer {tokens['engineer']}"}
        async with httpx.AsyncClient(base_url=base, timeout=30, headers=headers) as client:
            await wait_ready(client)
            taken = await client.post("/api/v1/control")
            if taken.status_code != 200:
                raise SystemExit(f"the control lease: {taken.status_code} {taken.text}")
            stop = asyncio.Event()
            moving = asyncio.create_task(mover(client, stop))
            await asyncio.sleep(2.0)

            # 1. no load
            await client.post("/api/v1/diagnostics/loops/reset")
            ticks = machine_ticks()
            await asyncio.sleep(args.quiet_seconds)
            quiet = misses((await client.get("/api/v1/diagnostics/loops")).json())
            quiet_stolen = stolen_share(ticks)

            # 2. load
            url = base.replace("http", "ws", 1) + f"/ws/telemetry?token={tokens['viewer']}"
            results: multiprocessing.Queue = multiprocessing.get_context("spawn").Queue()
            readers = multiprocessing.get_context("spawn").Process(
                target=readers_main, args=(url, args.clients, args.seconds, results), daemon=True)
            readers.start()
            assert await asyncio.to_thread(results.get, True, 120) == "started"
            seq0 = audit_seq(await client.post("/api/v1/diagnostics/loops/reset"))
            bytes0, t0 = audit_bytes(db) if db else 0, time.monotonic()
            ticks = machine_ticks()
            processes = {"REST load generator": os.getpid(), "telemetry clients": readers.pid}
            if daemon is not None:
                processes |= {"daemon": daemon.pid, **{f"child {pid}": pid for pid in children(daemon.pid)}}
            cpu0 = {k: cpu_seconds(p) for k, p in processes.items()}
            load = await request_load(base, tokens, args.rate, args.seconds)
            elapsed = time.monotonic() - t0
            cpu = {k: round((cpu_seconds(p) - cpu0[k]) / elapsed, 2) for k, p in processes.items()}
            loaded = misses((await client.get("/api/v1/diagnostics/loops")).json())
            loaded_stolen = stolen_share(ticks)
            per_client = await asyncio.to_thread(results.get, True, 60)
            readers.join(30)
            seq1 = audit_seq(await client.post("/api/v1/control"))  # a command: its row's number
            size = audit_bytes(db) - bytes0 if db else None
            stop.set()
            await moving
    finally:
        if daemon is not None:
            daemon.terminate()
            daemon.wait(30)
    rows = (seq1 - seq0) if seq0 is not None and seq1 is not None else None
    return {"seconds": args.seconds, "control_rate_hz": None if args.url else args.control_rate,
            "clients": args.clients,
            "rate_requested": args.rate, "rest": load, "telemetry_frames_per_client_per_s": round(per_client, 1),
            "misses_no_load": quiet, "misses_under_load": loaded,
            "cpu_stolen_share": {"no_load": quiet_stolen, "load": loaded_stolen},
            "cpu_share_of_one_core_under_load": cpu,
            "daemon": base if args.url else "started by the bench",
            "audit": {"rows_per_s": None if rows is None else round(rows / elapsed, 1),
                      "bytes_per_hour": None if size is None else int(size / elapsed * 3600),
                      "mb_per_hour": None if size is None else round(size / elapsed * 3600 / 1e6, 1)}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--quiet-seconds", type=float, default=20.0)
    parser.add_argument("--clients", type=int, default=100)
    parser.add_argument("--rate", type=float, default=200.0, help="REST requests a second")
    parser.add_argument("--control-rate", type=int, default=500, choices=[125, 500], help="the arms' rate (Hz)")
    parser.add_argument("--url", help="a running daemon to load (default: start one on simulated hardware)")
    parser.add_argument("--token", default=os.environ.get("ARMM_TOKEN"),
                        help="with --url: the token of every request (default: $ARMM_TOKEN)")
    figures = asyncio.run(run(parser.parse_args()))
    save("load", figures)


if __name__ == "__main__":
    main()
