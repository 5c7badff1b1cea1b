"""Recording to MCAP: what it costs the daemon and what it makes.

Starts ``armm-server`` on config.yaml's simulated hardware (as bench/load.py does), both arms
moving between targets, and in one run:

1. **off / recording, alternately**: ``--rounds`` pairs of ``--seconds`` phases, then one more
   off, the control loops' deadline misses and step times read from the daemon's diagnostics
   (reset before each phase), recording everything in the recording phases — the same run,
   compared as ratios (on a shared 2-core host a phase alone is noisy: hence the alternation);
2. **the file**: bytes per minute per topic (from the recording's own figures), and the whole;
3. **a 10-minute file**: written offline at the daemon's topic rates from the recorded messages
   (each topic's recorded messages repeated), then the time to open it and read its summary and
   index (a seeking reader), and to read one topic through;
4. **replay**: the recorded tracker frames decoded as fast as the replay driver can (× real time);
5. **armm-replay**: the planner re-run offline over the last recording's cycles (both arms), its
   speed × real time and how many of its commands differ from the recorded ones (none should).

    python -m bench.recording [--seconds 20] [--rounds 2] [--control-rate 500|125] [--realtime]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import time
from pathlib import Path

import httpx
import yaml

from bench.common import save
from bench.load import misses, mover, prepare, wait_ready


def phase_figures(diagnostics: dict) -> dict:
    out = misses(diagnostics)
    for name, d in diagnostics["arms"].items():
        out[name]["step_us"] = d["step_us"]
        out[name]["period_ms"] = d["period_ms"]
    return out


async def phase(client: httpx.AsyncClient, seconds: float, daemon_pid: int) -> dict:
    from bench.control_loop import cpu_seconds

    await client.post("/api/v1/diagnostics/loops/reset")
    cpu, started = cpu_seconds(daemon_pid), time.monotonic()
    await asyncio.sleep(seconds)
    out = phase_figures((await client.get("/api/v1/diagnostics/loops")).json())
    out["daemon_cpu_share"] = round((cpu_seconds(daemon_pid) - cpu) / (time.monotonic() - started), 3)
    return out


def ten_minute_file(recorded: list[Path], out: Path) -> dict:
    """A 10-minute file from a shorter recording's messages (repeated, re-stamped), then how long a
    reader takes to open it."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    messages = []
    schemas, channels = {}, {}
    for path in recorded:
        with open(path, "rb") as stream, contextlib.suppress(Exception):
            for schema, channel, message in make_reader(stream).iter_messages(log_time_order=True):
                schemas[schema.id] = schema
                channels[channel.id] = channel
                messages.append((channel.id, message.log_time, message.data))
    if not messages:
        return {}
    span = messages[-1][1] - messages[0][1]
    repeats = max(1, int(600e9 // max(span, 1)))
    started = time.perf_counter()
    with open(out, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in schemas.items()}
        channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
                       for cid, c in channels.items()}
        t0 = messages[0][1]
        for k in range(repeats):
            shift = k * (span + 1)
            for cid, t, data in messages:
                writer.add_message(channel_ids[cid], log_time=t - t0 + shift, data=data, publish_time=t - t0 + shift)
        writer.finish()
    written_s = time.perf_counter() - started
    size = out.stat().st_size
    started = time.perf_counter()
    with open(out, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        indexed = len(summary.chunk_indexes)
    open_s = time.perf_counter() - started
    started = time.perf_counter()
    with open(out, "rb") as stream:
        count = sum(1 for _ in make_reader(stream).iter_messages(topics=["/tracker/frames"]))
    topic_s = time.perf_counter() - started
    return {"minutes": round(repeats * span / 60e9, 2), "bytes": size, "write_s": round(written_s, 2),
            "open_and_index_s": round(open_s, 4), "chunks": indexed,
            "read_tracker_topic_s": round(topic_s, 3), "tracker_frames": count}


def replay_speed(recorded: list[Path]) -> dict:
    from drivers.replay import read_frames

    frames, first, last, started = 0, None, None, time.perf_counter()
    for path in recorded:
        for t, _number, _bodies in read_frames(path):
            first = t if first is None else first
            last = t
            frames += 1
    decode_s = time.perf_counter() - started
    span = 0.0 if first is None else last - first
    return {"frames": frames, "recorded_s": round(span, 2), "decode_s": round(decode_s, 3),
            "times_real_time": round(span / decode_s, 1) if decode_s else None}


def planner_rerun(recorded: list[Path]) -> dict:
    from armm_server.services.rerun import Rerun, recorded_config

    config = recorded_config(recorded)
    report = Rerun(recorded, config, config).run()
    return {"recorded_s": report["recording_s"], "rerun_s": report["seconds"],
            "times_real_time": report["speed_x_real_time"], "differing": report["differing"],
            "arms": {name: {k: arm[k] for k in ("cycles", "planned", "compared", "differing", "warm_up_differing",
                                                "max_difference_rad_s", "skipped")}
                     for name, arm in report["arms"].items()}}


async def run(args: argparse.Namespace) -> dict:
    import subprocess
    import sys
    import tempfile

    from bench.control_loop import free_port
    from bench.load import ROOT

    tmp = Path(tempfile.mkdtemp(prefix="armm-recording-"))
    config, tokens = prepare(tmp, args.control_rate)
    data = yaml.safe_load(config.read_text())
    data["recording"] = {"directory": str(tmp / "recordings")}
    if args.realtime:  # the arm loops at SCHED_FIFO, as on the lab machine (config.hardware.yaml)
        data.setdefault("control", {}).setdefault("realtime", {})["enabled"] = True
    config.write_text(yaml.safe_dump(data))
    port = free_port()
    daemon = subprocess.Popen([sys.executable, "-m", "armm_server.cli", "--config", str(config), "--port", str(port),
                               "--log-level", "warning"], cwd=ROOT, stdout=subprocess.DEVNULL)
    try:
        headers = {"Authorization": f"Bearer {tokens['engineer']}"}
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=30, headers=headers) as client:
            await wait_ready(client)
            assert (await client.post("/api/v1/control")).status_code == 200
            stop = asyncio.Event()
            moving = asyncio.create_task(mover(client, stop))
            await asyncio.sleep(3.0)
            phases: dict[str, list[dict]] = {"off": [], "recording": []}
            recorded = []
            for k in range(args.rounds):
                phases["off"].append(await phase(client, args.seconds, daemon.pid))
                started = await client.post("/api/v1/recordings", json={"name": f"bench-{k}"})
                assert started.status_code == 201, started.text
                phases["recording"].append(await phase(client, args.seconds, daemon.pid))
                recorded.append((await client.delete(f"/api/v1/recordings/bench-{k}")).json())
            phases["off"].append(await phase(client, args.seconds, daemon.pid))
            stop.set()
            await moving
    finally:
        daemon.terminate()
        daemon.wait(30)
    stopped = recorded[-1]
    minutes = max(stopped["duration_s"], 1e-9) / 60
    files = [Path(f["path"]) for f in stopped["files"]]
    by_topic: dict[str, float] = {}
    for path in files:
        by_topic = topic_bytes(path, by_topic)
    arms = [name for name in phases["off"][0] if name != "daemon_cpu_share"]
    totals = {kind: {name: {"states": sum(p[name]["states"] for p in runs),
                            "deadline_misses": sum(p[name]["deadline_misses"] for p in runs)}
                     for name in arms} for kind, runs in phases.items()}
    for kind in totals.values():
        for arm in kind.values():
            arm["miss_rate"] = round(arm["deadline_misses"] / max(arm["states"], 1), 6)
    figures = {
        "seconds_per_phase": args.seconds, "rounds": args.rounds, "control_rate_hz": args.control_rate,
        "realtime": args.realtime,
        "loops": phases, "loops_total": totals,
        "miss_ratio_recording_vs_off": {
            name: round(totals["recording"][name]["miss_rate"] / max(totals["off"][name]["miss_rate"], 1e-9), 2)
            for name in totals["off"]},
        "step_p99_us": {kind: {name: [p[name]["step_us"]["p99"] for p in runs] for name in arms}
                        for kind, runs in phases.items()},
        "daemon_cpu_share": {kind: [p["daemon_cpu_share"] for p in runs] for kind, runs in phases.items()},
        "recording": {"messages": stopped["messages"], "dropped": stopped["dropped"], "bytes": stopped["bytes"],
                      "duration_s": stopped["duration_s"], "bytes_per_minute": round(stopped["bytes"] / minutes),
                      "bytes_per_minute_by_topic": {t: round(b / minutes) for t, b in sorted(by_topic.items())},
                      "messages_by_topic": stopped["messages_by_topic"]},
        "ten_minute_file": ten_minute_file(files, tmp / "ten-minutes.mcap"),
        "replay": replay_speed(files),
        "planner_rerun": planner_rerun(files),
    }
    return figures


def topic_bytes(path: Path, into: dict) -> dict:
    """Compressed bytes per topic: each chunk's compressed size shared out by its messages' sizes."""
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        topics = {cid: c.topic for cid, c in summary.channels.items()}
        raw: dict[str, int] = {}
        for _schema, channel, message in reader.iter_messages():
            raw[channel.topic] = raw.get(channel.topic, 0) + len(message.data)
        total_raw = sum(raw.values()) or 1
        total = path.stat().st_size
        for topic, size in raw.items():
            into[topic] = into.get(topic, 0) + total * size / total_raw
        del topics
    return into


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="each phase")
    parser.add_argument("--rounds", type=int, default=2, help="off/recording pairs (then one more off)")
    parser.add_argument("--control-rate", type=int, default=500, choices=(125, 500))
    parser.add_argument("--realtime", action="store_true", help="the arm loops at SCHED_FIFO (needs CAP_SYS_NICE)")
    args = parser.parse_args()
    figures = asyncio.run(run(args))
    path = save("recording-realtime" if args.realtime else "recording", figures)
    import json

    print(json.dumps(figures, indent=2))
    print(f"saved {path}")


if __name__ == "__main__":
    main()
