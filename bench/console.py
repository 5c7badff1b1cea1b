"""The console in a browser: how fast it draws, whether its memory grows, what telemetry it reads.

Starts ``armm-server`` on config.yaml's simulated hardware (as bench/load.py does), opens the
console in headless Chromium (Debian's, as the browser tests), moves both arms between targets,
and measures:

1. the **default scene**: the 3D view's frames drawn per second, its draw time per frame (the
   CPU side: WebGL work is queued to the GPU process), and the telemetry's bytes per second;
2. **50 objects**: as many simulated bodies, each registered as an obstacle, the same figures;
3. **memory** over ``--minutes`` (10 by default) with the 50 objects: the page's live JS heap
   (after a full collection, ``--js-flags=--expose-gc``) and the
   browser's processes' resident memory every 10 s, with the growth of the heap from the second
   minute (the plots' 60 s have filled) to the last;
4. **the arms meanwhile**: every time an arm left its loop (a transition to ``fault`` or
   ``standby``: its robot's watchdog, a lost tracker, a stall), read from ``/api/v1/events``
   through the whole run, and each arm's deadline misses over the states it received.

On a host without a GPU (this VM, CI) WebGL is drawn in software (SwiftShader) and the console
caps itself at 15 frames a second there; the bench measures it uncapped (``?fps=max``), which is
what a clinician's machine with a GPU would be held to (goal: ≥ 30 fps, no growth). Chromium runs
at nice 10, as in the browser tests: run as root, its GPU process raises itself to −8 and, drawing
in software, would take the cores from the simulated devices (a console elsewhere never does).

    python -m bench.console [--minutes 10] [--seconds 20]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import time
from pathlib import Path

import httpx

from bench.common import save
from bench.control_loop import DOWN, TARGETS
from bench.load import children, mover, start_daemon, wait_ready
from tests.browser.chromium import ARGS, CHROMIUM, chromium_below_the_daemon

SAMPLE = """() => { if (window.gc) window.gc();  // the live heap, not garbage yet to be collected
    const v = window.armmView; const t = [...v.renderTimes].sort((a, b) => a - b);
    return { renders: v.renders, frames: window.armm.frames, bytes: window.armm.bytes,
             heap: performance.memory ? performance.memory.usedJSHeapSize : null,
             draw_p50_ms: t[Math.floor(t.length / 2)], draw_p99_ms: t[Math.floor(t.length * 0.99)],
             renderer: v.gpu.name }; }"""


def rss_mb(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
    return round(total / 1024, 1)


def descendants(pid: int) -> list[int]:
    out, frontier = [], [pid]
    while frontier:
        kids = [c for p in frontier for c in children(p)]
        out += kids
        frontier = kids
    return out


async def measure(page, seconds: float) -> dict:
    a = await page.evaluate(SAMPLE)
    t0 = time.monotonic()
    await asyncio.sleep(seconds)
    b = await page.evaluate(SAMPLE)
    elapsed = time.monotonic() - t0
    return {"fps": round((b["renders"] - a["renders"]) / elapsed, 1),
            "telemetry_frames_per_s": round((b["frames"] - a["frames"]) / elapsed, 1),
            "telemetry_bytes_per_s": int((b["bytes"] - a["bytes"]) / elapsed),
            "draw_p50_ms": b["draw_p50_ms"], "draw_p99_ms": b["draw_p99_ms"], "renderer": b["renderer"]}


async def add_objects(client: httpx.AsyncClient, count: int) -> None:
    """``count`` simulated bodies on a ring around the room, each an obstacle of its own."""
    import math

    for k in range(count):
        angle = 2 * math.pi * k / count
        position = [1100 * math.cos(angle), 1100 * math.sin(angle), 150.0 + 10 * (k % 5)]
        (await client.post("/api/v1/sim/bodies", json={"name": f"B{k}", "position_mm": position})).raise_for_status()
    deadline = time.monotonic() + 60
    while True:
        world = (await client.get("/api/v1/world")).json()
        if sum(b["name"].startswith("B") and b["valid"] for b in world["bodies"]) >= count:
            break
        if time.monotonic() > deadline:
            raise RuntimeError("the simulated bodies were not all seen in 60 s")
        await asyncio.sleep(0.2)
    for k in range(count):
        for _ in range(50):  # a body the tracker lost a moment ago (a busy host) is refused until seen again
            made = await client.post("/api/v1/objects", json={"label": f"B{k}", "body": f"B{k}", "kind": "static",
                                                               "dims_mm": [60, 60, 120]})
            if made.status_code != 409:
                break
            await asyncio.sleep(0.1)
        made.raise_for_status()


async def watch_arms(client: httpx.AsyncClient, stop: asyncio.Event, stops: list[dict]) -> None:
    """Every arm transition to fault or standby while the console draws (the bench moves the arms
    between targets and never stops them itself)."""
    since = 0
    while not stop.is_set():
        with contextlib.suppress(httpx.HTTPError):
            page = (await client.get("/api/v1/events", params={"since": since})).json()
            since = page["last_seq"]
            stops += [{"message": e["message"], "wall_time_s": e["wall_time_s"]} for e in page["events"]
                      if e["kind"] == "transition" and ("→ fault" in e["message"] or "→ standby" in e["message"])]
            if page["missed"]:
                stops.append({"message": f"{page['missed']} events evicted before they were read", "wall_time_s": None})
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), 2.0)


async def loop_misses(client: httpx.AsyncClient) -> dict:
    arms = (await client.get("/api/v1/diagnostics/loops")).json()["arms"]
    return {name: {"deadline_misses": d["deadline_misses"], "cycles": d["cycles"]} for name, d in arms.items()}


async def run(args: argparse.Namespace) -> dict:
    from playwright.async_api import async_playwright

    daemon, base, tokens, _db = start_daemon(500)
    try:
        headers = {"Authorization": f"Bearer {tokens['engineer']}"}
        async with httpx.AsyncClient(base_url=base, timeout=30, headers=headers) as client, \
                async_playwright() as p:
            await wait_ready(client)
            (await client.post("/api/v1/control")).raise_for_status()
            stop = asyncio.Event()
            moving = asyncio.create_task(mover(client, stop))
            arm_stops: list[dict] = []
            watching = asyncio.create_task(watch_arms(client, stop, arm_stops))
            (await client.post("/api/v1/diagnostics/loops/reset")).raise_for_status()
            browser = await p.chromium.launch(executable_path=CHROMIUM, args=[*ARGS, "--enable-precise-memory-info",
                                                                             "--js-flags=--expose-gc"],
                                              headless=True)
            chromium_below_the_daemon()
            page = await browser.new_page(viewport={"width": 1600, "height": 1000})
            await page.goto(f"{base}/?fps=max&token={tokens['viewer']}")
            await page.wait_for_function("window.armmView && window.armmView.describe().frames > 0", timeout=30_000)
            chromium_below_the_daemon()  # its GPU process's threads too, now that it draws
            await asyncio.sleep(3.0)
            default = await measure(page, args.seconds)
            await add_objects(client, 50)
            await page.wait_for_function("Object.keys(window.armmView.describe().objects).length >= 50",
                                         timeout=30_000)
            await asyncio.sleep(3.0)
            many = await measure(page, args.seconds)
            browser_pids = [pid for pid in descendants(os.getpid())
                            if Path(f"/proc/{pid}/comm").exists()
                            and Path(f"/proc/{pid}/comm").read_text().startswith("chrom")]
            memory = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.minutes * 60:
                sample = await page.evaluate(SAMPLE)
                memory.append({"t_s": round(time.monotonic() - t0, 1),
                               "heap_mb": None if sample["heap"] is None else round(sample["heap"] / 1e6, 2),
                               "browser_rss_mb": rss_mb(browser_pids)})
                await asyncio.sleep(10.0)
            await browser.close()
            misses = await loop_misses(client)
            stop.set()
            await moving
            await watching
    finally:
        daemon.terminate()
        daemon.wait(30)
    # the plots hold 60 s: the heap fills for the first minute by design; growth is the last
    # minute's mean against the second minute's
    second = [m["heap_mb"] for m in memory if m["heap_mb"] is not None and 60 <= m["t_s"] < 120]
    last = [m["heap_mb"] for m in memory if m["heap_mb"] is not None and m["t_s"] >= memory[-1]["t_s"] - 60]
    growth = round(sum(last) / len(last) - sum(second) / len(second), 2) if second and last else None
    return {"default_scene": default, "with_50_objects": many, "minutes": args.minutes,
            "heap_growth_mb": growth, "arm_stops": len(arm_stops), "arm_stop_events": arm_stops,
            "loop_misses": misses, "memory": memory, "targets": list(TARGETS), "orientation": DOWN}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="how long memory is watched")
    parser.add_argument("--seconds", type=float, default=20.0, help="each frame-rate measurement")
    figures = asyncio.run(run(parser.parse_args()))
    save("console", figures)


if __name__ == "__main__":
    main()
