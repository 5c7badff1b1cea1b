"""The daemon under authenticated load (issue: access control and the audit log).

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
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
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
from bench.control_loop import DOWN, TARGETS, free_port, machine_ticks

ROOT = Path(__file__).resolve().parent.parent
READS = ["/api/v1/arms", "/api/v1/arms/ur10", "/api/v1/world", "/api/v1/catheter", "/api/v1/control",
         "/api/v1/safety", "/api/v1/events?since=0", "/api/v1/objects"]


def prepare(tmp: Path) -> tuple[Path, dict[str, str]]:
    data = yaml.safe_load((ROOT / "config.yaml").read_text())
    data["tracking"]["registration"]["store"] = None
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


async def reader(url: str, counts: list[int], index: int, stop: asyncio.Event) -> None:
    async with websockets.connect(url, max_size=None, open_timeout=30) as ws:
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(ws.recv(), 1.0)
                counts[index] += 1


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
    async with httpx.AsyncClient(base_url=base, timeout=30, limits=limits) as client:
        async def one(k: int) -> None:
            if k % 20 == 0:
                kind, call = "presence", client.post("/api/v1/control", headers=operator)
                expected = 200
            elif k % 50 == 1:
                kind = "refused target"
                call = client.post("/api/v1/arms/ur5/target", headers=operator,
                                   json={"position_mm": [5000.0, 0.0, 0.0], "rotvec_rad": DOWN})
                expected = 422
            else:
                kind, call, expected = "read", client.get(READS[k % len(READS)], headers=viewer), 200
            t = time.perf_counter()
            try:
                response = await call
                status = response.status_code
            except httpx.HTTPError as error:
                status = type(error).__name__
            latencies[kind].append((time.perf_counter() - t) * 1e3)
            if status != expected:
                errors[f"{kind}: {status}"] = errors.get(f"{kind}: {status}", 0) + 1

        tasks = []
        start = time.perf_counter()
        for k in range(int(rate * seconds)):
            delay = start + k / rate - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            tasks.append(asyncio.create_task(one(k)))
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


def misses(diagnostics: dict) -> dict:
    out = {}
    for name, d in diagnostics["arms"].items():
        states = d["cycles"] + d["skipped_samples"]
        out[name] = {"states": states, "deadline_misses": d["deadline_misses"],
                     "miss_rate": round(d["deadline_misses"] / max(states, 1), 6)}
    return out


def audit_rows(db: Path) -> int:
    with contextlib.closing(sqlite3.connect(db)) as reader_db:
        return reader_db.execute("SELECT count(*) FROM audit").fetchone()[0]


def audit_bytes(db: Path) -> int:
    return sum(p.stat().st_size for p in db.parent.glob(db.name + "*"))


def stolen_share(before: tuple[int, int]) -> float:
    after = machine_ticks()
    return round((after[1] - before[1]) / max(after[0] - before[0], 1), 4)


async def run(args: argparse.Namespace) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="armm-load-"))
    config, tokens = prepare(tmp)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    daemon = subprocess.Popen([sys.executable, "-m", "armm_server.cli", "--config", str(config), "--port", str(port),
                               "--log-level", "warning"], cwd=ROOT, stdout=subprocess.DEVNULL)
    db = tmp / "state" / "audit.db"
    try:
        headers = {"Authorization": f"Bearer {tokens['engineer']}"}
        async with httpx.AsyncClient(base_url=base, timeout=30, headers=headers) as client:
            for _ in range(1200):
                with contextlib.suppress(httpx.TransportError):
                    if (await client.get("/ready")).status_code == 200:
                        break
                await asyncio.sleep(0.05)
            else:
                raise RuntimeError("the daemon was not ready in 60 s")
            (await client.post("/api/v1/control")).raise_for_status()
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
            counts = [0] * args.clients
            url = f"ws://127.0.0.1:{port}/ws/telemetry?token={tokens['viewer']}"
            readers = [asyncio.create_task(reader(url, counts, i, stop)) for i in range(args.clients)]
            await asyncio.sleep(2.0)
            await client.post("/api/v1/diagnostics/loops/reset")
            rows0, bytes0, t0 = audit_rows(db), audit_bytes(db), time.monotonic()
            ticks = machine_ticks()
            frames0 = sum(counts)
            load = await request_load(base, tokens, args.rate, args.seconds)
            elapsed = time.monotonic() - t0
            loaded = misses((await client.get("/api/v1/diagnostics/loops")).json())
            loaded_stolen = stolen_share(ticks)
            frames = sum(counts) - frames0
            rows, size = audit_rows(db) - rows0, audit_bytes(db) - bytes0
            stop.set()
            await asyncio.gather(moving, *readers, return_exceptions=True)
    finally:
        daemon.terminate()
        daemon.wait(30)
    return {"seconds": args.seconds, "clients": args.clients, "rate_requested": args.rate,
            "rest": load, "telemetry_frames_per_client_per_s": round(frames / args.clients / elapsed, 1),
            "misses_no_load": quiet, "misses_under_load": loaded,
            "cpu_stolen_share": {"no_load": quiet_stolen, "load": loaded_stolen},
            "audit": {"rows_per_s": round(rows / elapsed, 1), "bytes_per_hour": int(size / elapsed * 3600),
                      "mb_per_hour": round(size / elapsed * 3600 / 1e6, 1)}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--quiet-seconds", type=float, default=20.0)
    parser.add_argument("--clients", type=int, default=100)
    parser.add_argument("--rate", type=float, default=200.0)
    figures = asyncio.run(run(parser.parse_args()))
    save("load", figures)


if __name__ == "__main__":
    main()
