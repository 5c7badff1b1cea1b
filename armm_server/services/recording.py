"""Recordings: what the daemon saw and did, to MCAP files (API: /api/v1/recordings).

A recording takes each topic at its own rate from where the daemon has it first — every tracker
frame as it is ingested (120 Hz), every control cycle of each arm from its loop's ring
(arms/cycles.py: 500 Hz, the state, the command and the planner's terms), the scene at
``recording.scene_hz`` (from the telemetry's frames), the catheter sampled at
``recording.catheter_hz``, every event and every API command as they happen — and hands it to the
recording's writer thread (mcap_file.py), which encodes and writes it. Nothing here waits on a
disk or encodes on the event loop; the arms' loops only append rows to their rings, and only
while a recording asks (measured in bench/recording.py). One recording at a time.

Files: ``<recording.directory>/<name>-0001.mcap``, ``-0002`` after a rotation. Each file carries
the configuration, the registration in force and the camera rig (metadata and attachments).
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mcap.reader import make_reader

from planner.se3 import make_transform

from . import recording_topics as topics
from .mcap_file import RecordingWriter, Topic

if TYPE_CHECKING:
    from ..arms.cycles import CycleRing
    from ..arms.handle import ArmHandle
    from ..config import RecordingConfig
    from ..events import Event, EventLog
    from ..tracking import TrackingTask
    from .catheter import CatheterService
    from .foxglove_live import FoxgloveLive
    from .telemetry import Telemetry

COMPONENT = "recording"
NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class RecordingRefused(Exception):
    def __init__(self, status: int, field: str | None, detail: str) -> None:
        super().__init__(detail)
        self.status, self.field, self.detail = status, field, detail


@dataclass
class _Session:
    name: str
    groups: frozenset[str]
    writer: RecordingWriter
    started_wall: float
    started_mono: float = field(default_factory=time.monotonic)
    reported_drops: int = 0


class Recorder:
    """Given the rings of the arms' cycles, the arm handles (their TCPs for /tf), the tracking
    task, the telemetry service, the catheter service, the event log, and what goes into every
    file (metadata and attachments, asked at each start); and the Foxglove live server, if there is
    one, which takes every topic one of its clients subscribes to, recording or not."""

    def __init__(self, config: RecordingConfig, *, rings: Mapping[str, CycleRing], arms: Mapping[str, ArmHandle],
                 tracking: TrackingTask, telemetry: Telemetry, catheter: CatheterService, events: EventLog,
                 file_contents: Callable[[], tuple[dict[str, dict[str, str]], dict[str, tuple[str, bytes]]]],
                 live: FoxgloveLive | None = None) -> None:
        self.config = config
        self.live = live
        self._offset_ns = time.time_ns() - time.monotonic_ns()  # wall − monotonic (again at each start)
        self._next_scene_ns = 0
        self._reported_live_drops = 0
        self.rings = rings
        self.arms = arms
        self.tracking = tracking
        self.telemetry = telemetry
        self.catheter = catheter
        self.events = events
        self.file_contents = file_contents
        self.directory = Path(config.directory).expanduser()
        self.session: _Session | None = None
        tracking.add_frame_listener(self._on_tracker_frame)
        telemetry.add_frame_listener(self._on_telemetry_frame)
        events.subscribe(self._on_event)

    # ---- starting, stopping, listing -------------------------------------------------------------

    def start(self, name: str, groups: Iterable[str] | None = None) -> dict:
        if self.session is not None:
            raise RecordingRefused(409, None, f"recording {self.session.name!r} is running: stop it first")
        if not NAME.match(name):
            raise RecordingRefused(422, "name", "a recording's name is 1–64 of A–Z a–z 0–9 _ . -")
        chosen = frozenset(groups) if groups is not None else frozenset(topics.GROUPS)
        unknown = sorted(chosen - set(topics.GROUPS))
        if unknown or not chosen:
            raise RecordingRefused(422, "topics", f"topics must be some of {', '.join(topics.GROUPS)}"
                                   + (f"; not {', '.join(unknown)}" if unknown else ""))
        if any(self.directory.glob(f"{name}-*.mcap")):
            raise RecordingRefused(409, "name", f"a recording named {name!r} exists in {self.directory}")
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            metadata, attachments = self.file_contents()
            metadata["armm.recording"] = {"name": name, "topics": ",".join(sorted(chosen))}
            cfg = self.config
            writer = RecordingWriter(self.directory, name, max_file_bytes=int(cfg.max_file_mb * 1e6),
                                     chunk_s=cfg.chunk_s, chunk_bytes=cfg.chunk_bytes, compression=cfg.compression,
                                     queue_limit=cfg.queue_limit, metadata=metadata, attachments=attachments,
                                     nice=cfg.writer_nice, idle=cfg.writer_idle)
        except OSError as error:
            raise RecordingRefused(503, None, f"cannot write a recording in {self.directory}: {error}") from None
        self._offset_ns = time.time_ns() - time.monotonic_ns()
        self.session = _Session(name, chosen, writer, time.time())
        self._enable_rings()
        self.events.emit(COMPONENT, "recording", f"recording {name!r} started ({', '.join(sorted(chosen))})",
                         recording=name)
        return self.describe_session(self.session)

    async def stop(self, name: str) -> dict:
        session = self.session
        if session is None or session.name != name:
            if self._files(name):
                raise RecordingRefused(409, None, f"recording {name!r} is not running")
            raise RecordingRefused(404, None, f"no recording named {name!r}")
        self._drain()
        self.session = None
        self._enable_rings()
        await asyncio.to_thread(session.writer.close)
        out = self.describe_session(session, running=False)
        self.events.emit(COMPONENT, "recording", f"recording {name!r} stopped: {out['messages']} messages, "
                         f"{out['bytes']} bytes" + (f", {out['dropped']} dropped" if out["dropped"] else ""),
                         logging.WARNING if out["dropped"] or out["error"] else logging.INFO, recording=name)
        return out

    async def close(self) -> None:
        if self.session is not None:
            await self.stop(self.session.name)

    def describe_session(self, session: _Session, running: bool = True) -> dict:
        w = session.writer
        s = w.stats
        duration = 0.0 if s.first_ns is None else (s.last_ns - s.first_ns) / 1e9
        return {"name": session.name, "running": running, "topics": sorted(session.groups),
                "started_at": session.started_wall, "duration_s": round(duration, 3),
                "files": [{"path": str(f.path), "bytes": f.bytes, "messages": f.messages} for f in w.files],
                "bytes": sum(f.bytes for f in w.files), "messages": s.messages, "dropped": s.dropped,
                "messages_by_topic": dict(s.by_topic), "error": s.error}

    def _files(self, name: str) -> list[Path]:
        return sorted(self.directory.glob(f"{name}-[0-9][0-9][0-9][0-9].mcap"))

    def list(self) -> list[dict]:
        """Every recording in the directory (the running one with its live figures)."""
        names = sorted({p.name.rsplit("-", 1)[0] for p in self.directory.glob("*-[0-9][0-9][0-9][0-9].mcap")})
        return [self.get(name) for name in names]

    def get(self, name: str) -> dict:
        if self.session is not None and self.session.name == name:
            return self.describe_session(self.session)
        files = self._files(name)
        if not files:
            raise RecordingRefused(404, None, f"no recording named {name!r}")
        return summarise(name, files)

    # ---- what comes in --------------------------------------------------------------------------

    def wall_ns(self, monotonic_ns: int) -> int:
        return monotonic_ns + self._offset_ns

    def _wants(self, group: str, topic: Topic) -> bool:
        """Someone takes this topic now: the recording (its groups), or a live client."""
        session = self.session
        if session is not None and group in session.groups:
            return True
        live = self.live
        return live is not None and live.wants(topic.name)

    def _put(self, group: str, topic: Topic, monotonic_ns: int, payload: Any) -> None:
        wall = self.wall_ns(monotonic_ns)
        session = self.session
        if session is not None and group in session.groups:
            session.writer.put(topic, wall, payload)
        live = self.live
        if live is not None and live.wants(topic.name):
            live.put(topic, wall, payload)

    def _on_tracker_frame(self, frame: Any, world: Any) -> None:
        stamp = frame.arrival_ns
        if self._wants("tracker", topics.TRACKER):
            self._put("tracker", topics.TRACKER, stamp, frame)
        if self._wants("tracker", topics.WORLD):
            self._put("tracker", topics.WORLD, stamp, world)
        tf = topics.tf_topic()
        if not self._wants("tracker", tf):
            return
        poses = {name: make_transform(b.position, b.rotation) for name, b in world.bodies.items() if b.valid}
        for name, arm in self.arms.items():
            if arm.sample is not None:
                poses[f"{name}/tcp"] = arm.kin.tcp_pose().copy()
        tip = self.catheter.tip_pose()
        if tip is not None:
            poses["catheter/tip"] = tip
        self._put("tracker", tf, stamp, (self.wall_ns(stamp), poses))

    def on_world(self, records: list, stamp_ns: int) -> None:
        """The objects as the arms' steps see them now (System.add_world_listener)."""
        if self._wants("arms", topics.PLANNER_WORLD):
            self._put("arms", topics.PLANNER_WORLD, time.monotonic_ns(), (stamp_ns, list(records)))

    def _on_telemetry_frame(self, frame: dict) -> None:
        scene = topics.scene_topic()
        if self._wants("scene", scene):
            stamp = frame["stamp_ns"]
            if stamp < self._next_scene_ns:
                return
            self._next_scene_ns = stamp + int(1e9 / self.config.scene_hz)
            self._put("scene", scene, stamp, (self.wall_ns(stamp), frame))

    def _on_event(self, event: Event) -> None:
        if self._wants("events", topics.EVENTS):
            self._put("events", topics.EVENTS, event.stamp_ns, event.as_dict())

    def on_command(self, row: dict) -> None:
        """An API request as the audit log recorded it."""
        if self._wants("commands", topics.COMMANDS):
            self._put("commands", topics.COMMANDS, time.monotonic_ns(), dict(row))

    # ---- the task that drains the rings and samples the catheter -----------------------------------

    async def run(self) -> None:
        period = 1.0 / self.config.catheter_hz
        while True:
            await asyncio.sleep(period)
            self._enable_rings()
            self._drain()
            if self._wants("catheter", topics.CATHETER):
                self._put("catheter", topics.CATHETER, time.monotonic_ns(), self.catheter.status())
            live = self.live
            if live is not None and live.dropped > self._reported_live_drops:
                self.events.emit(COMPONENT, "dropped", f"Foxglove live: {live.dropped - self._reported_live_drops} "
                                 "messages dropped (its encoder fell behind)", logging.WARNING)
                self._reported_live_drops = live.dropped
            session = self.session
            if session is None:
                continue
            dropped = session.writer.stats.dropped
            if dropped > session.reported_drops:
                self.events.emit(COMPONENT, "dropped", f"recording {session.name!r}: "
                                 f"{dropped - session.reported_drops} messages dropped (the writer fell behind)",
                                 logging.WARNING)
                session.reported_drops = dropped
            if session.writer.stats.error:
                self.events.emit(COMPONENT, "fault", f"recording {session.name!r} failed: "
                                 f"{session.writer.stats.error}", logging.ERROR)
                await self.stop(session.name)

    def _enable_rings(self) -> None:
        """Each arm's loop appends its cycles only while someone takes them."""
        for name, ring in self.rings.items():
            wanted = self._wants("arms", topics.cycles_topic(name))
            if wanted and not ring.enabled:
                ring.drain()  # what was in the ring before belongs to nobody
                ring.set_enabled(True)
            elif not wanted and ring.enabled:
                ring.set_enabled(False)

    def _drain(self) -> None:
        for name, ring in self.rings.items():
            if not ring.enabled:
                continue
            cycles = ring.drain()
            if cycles.lost:
                self.events.emit(COMPONENT, "dropped", f"{cycles.lost} cycles of {name} lost (the recorder's ring "
                                 "was overrun)", logging.WARNING)
            if not len(cycles):
                continue
            topic = topics.cycles_topic(name)
            stamps = cycles.column("arrival_ns")
            for stamp, ints, floats in zip(stamps.tolist(), cycles.ints.tolist(), cycles.floats.tolist(), strict=True):
                self._put("arms", topic, stamp, (ints, floats))


def summarise(name: str, files: list[Path]) -> dict:
    """A finished recording's figures from its files' summaries (an unfinished file — a crash —
    is read through to its last whole chunk)."""
    messages, first, last, by_topic, error = 0, None, None, {}, None
    for path in files:
        try:
            with open(path, "rb") as stream:
                summary = make_reader(stream).get_summary()
            if summary is None or summary.statistics is None:
                raise ValueError("no summary")
            stats = summary.statistics
            messages += stats.message_count
            first = stats.message_start_time if first is None else min(first, stats.message_start_time)
            last = stats.message_end_time if last is None else max(last, stats.message_end_time)
            for channel_id, count in stats.channel_message_counts.items():
                topic = summary.channels[channel_id].topic
                by_topic[topic] = by_topic.get(topic, 0) + count
        except Exception as exc:
            error = f"{path.name}: not finished ({type(exc).__name__}); readable up to its last whole chunk"
    return {"name": name, "running": False, "files": [{"path": str(p), "bytes": p.stat().st_size} for p in files],
            "bytes": sum(p.stat().st_size for p in files), "messages": messages,
            "duration_s": 0.0 if first is None else round((last - first) / 1e9, 3),
            "started_at": None if first is None else first / 1e9, "messages_by_topic": by_topic, "error": error}


def file_contents(config_json: str, registration: Callable[[], dict], cameras: list[dict]
                  ) -> Callable[[], tuple[dict[str, dict[str, str]], dict[str, tuple[str, bytes]]]]:
    """What every file of a recording carries: the configuration (attachment ``config.json``),
    the registration in force (metadata ``armm.registration``), the camera rig (attachment
    ``camera_rig.json``)."""
    def contents() -> tuple[dict[str, dict[str, str]], dict[str, tuple[str, bytes]]]:
        reg = registration()
        metadata = {"armm.registration": {k: json.dumps(v) for k, v in reg.items()},
                    "armm": {"daemon": "armm", "units": "see docs/recording.md"}}
        attachments = {"config.json": ("application/json", config_json.encode()),
                       "camera_rig.json": ("application/json", json.dumps(cameras).encode())}
        return metadata, attachments
    return contents
