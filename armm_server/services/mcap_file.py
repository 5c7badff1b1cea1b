"""One recording on disk: MCAP files written from a thread of their own, rotated by size.

The daemon's tasks hand messages over (:meth:`RecordingWriter.put`: a queue, no I/O, no
encoding); the writer thread encodes them (JSON, or Foxglove's protobuf), writes them with the
``mcap`` package in chunks, and finishes a chunk every ``chunk_s`` (a crash — the daemon's, the
machine's — loses at most that chunk: everything before it is complete on disk, readable by any
MCAP reader that does not need the summary). A file that reaches ``max_file_bytes`` is finished
(summary, indexes) and the next one opened, with the same metadata and attachments, so each file
opens on its own in Foxglove. A message the queue has no room for is dropped and counted. The thread runs at
Linux's SCHED_IDLE (``recording.writer_idle``): it takes only CPU time no other thread wants, and
whatever wakes — an arm's loop, the event loop — takes its core at once; at niceness 10 alone it
still shared a core with the loops it woke beside (bench/recording.py compares both). Closing a
recording lifts it back to ``recording.writer_nice`` so that what is queued is written promptly.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

Encoder = Callable[[Any], bytes]


def run_in_background(native_id: int, nice: int, idle: bool) -> str:
    """Lower one thread: SCHED_IDLE when ``idle`` (else, or where refused, the niceness ``nice``).
    Returns the policy it got ("idle", "nice <n>", or "normal")."""
    if idle:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(native_id, os.SCHED_IDLE, os.sched_param(0))
            return "idle"
    else:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(native_id, os.SCHED_OTHER, os.sched_param(0))
    if nice:
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, native_id, nice)
            return f"nice {nice}"
    return "normal"


@dataclass(frozen=True)
class Topic:
    """A channel: its name, its schema (name, encoding, data) and how a payload becomes bytes."""

    name: str
    schema_name: str
    schema_encoding: str  # "jsonschema" | "protobuf"
    schema_data: bytes
    message_encoding: str  # "json" | "protobuf"
    encode: Encoder


def json_topic(name: str, schema_name: str, schema: dict, convert: Callable[[Any], Any] | None = None) -> Topic:
    """A JSON topic; ``convert`` makes the payload a JSON value (on the writer thread)."""
    def encode(payload: Any) -> bytes:
        return json.dumps(convert(payload) if convert else payload, separators=(",", ":")).encode()

    return Topic(name, schema_name, "jsonschema", json.dumps(schema).encode(), "json", encode)


@dataclass
class FileInfo:
    path: Path
    bytes: int = 0
    messages: int = 0


@dataclass
class WriterStats:
    messages: int = 0
    dropped: int = 0
    bytes: int = 0
    by_topic: dict[str, int] = field(default_factory=dict)
    bytes_by_topic: dict[str, int] = field(default_factory=dict)
    first_ns: int | None = None
    last_ns: int | None = None
    error: str | None = None


class RecordingWriter:
    def __init__(self, directory: Path, name: str, *, max_file_bytes: int, chunk_s: float, chunk_bytes: int,
                 compression: str, queue_limit: int, metadata: dict[str, dict[str, str]],
                 attachments: dict[str, tuple[str, bytes]], nice: int = 0, idle: bool = False) -> None:
        self.directory = directory
        self.name = name
        self.max_file_bytes = max_file_bytes
        self.chunk_s = chunk_s
        self.chunk_bytes = chunk_bytes
        self.compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                            "none": CompressionType.NONE}[compression]
        self.metadata = metadata
        self.attachments = attachments
        self.nice = nice
        self.idle = idle
        self.policy = "normal"
        self.queue: queue.Queue[tuple[Topic, int, Any] | None] = queue.Queue(queue_limit)
        self.stats = WriterStats()
        self.files: list[FileInfo] = []
        self._writer: Writer | None = None
        self._stream: Any = None
        self._channels: dict[str, int] = {}
        self._thread = threading.Thread(target=self._run, name=f"armm:recording:{name}", daemon=True)
        self._open()  # the first file now: a directory that cannot be written refuses the start
        self._thread.start()

    # ---- from the daemon's tasks -----------------------------------------------------------------

    def put(self, topic: Topic, log_time_ns: int, payload: Any) -> bool:
        try:
            self.queue.put_nowait((topic, log_time_ns, payload))
            return True
        except queue.Full:
            self.stats.dropped += 1
            return False

    def close(self, timeout_s: float = 30.0) -> None:
        """Write what is queued, finish the file, stop the thread."""
        if self.idle and self._thread.native_id is not None:  # what is queued written now, not when the host idles
            self.policy = run_in_background(self._thread.native_id, self.nice, idle=False)
        self.queue.put(None)
        self._thread.join(timeout_s)

    # ---- the writer thread -----------------------------------------------------------------------

    def _path(self) -> Path:
        return self.directory / f"{self.name}-{len(self.files) + 1:04d}.mcap"

    def _open(self) -> None:
        path = self._path()
        self._stream = open(path, "xb")  # noqa: SIM115 - closed in _finish
        writer = Writer(self._stream, chunk_size=self.chunk_bytes, compression=self.compression)
        writer.start(profile="", library="armm")
        for key, values in self.metadata.items():
            writer.add_metadata(key, values)
        now = time.time_ns()
        for file_name, (media_type, data) in self.attachments.items():
            writer.add_attachment(create_time=now, log_time=now, name=file_name, media_type=media_type, data=data)
        self._writer = writer
        self._channels = {}
        self.files.append(FileInfo(path))

    def _finish(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._stream.close()
            self.files[-1].bytes = self.files[-1].path.stat().st_size
            self._writer = None

    def _channel(self, topic: Topic) -> int:
        channel = self._channels.get(topic.name)
        if channel is None:
            assert self._writer is not None
            schema = self._writer.register_schema(topic.schema_name, topic.schema_encoding, topic.schema_data)
            channel = self._writer.register_channel(topic.name, topic.message_encoding, schema)
            self._channels[topic.name] = channel
        return channel

    def _run(self) -> None:
        # this thread only (a policy and a niceness are a thread's on Linux): below the control loops
        self.policy = run_in_background(threading.get_native_id(), self.nice, self.idle)
        next_flush = time.monotonic() + self.chunk_s
        try:
            while True:
                try:
                    item = self.queue.get(timeout=max(0.0, next_flush - time.monotonic()))
                except queue.Empty:
                    item = ()  # type: ignore[assignment]
                if item is None:
                    break
                if item:
                    self._write(*item)
                if time.monotonic() >= next_flush:
                    self._flush()
                    next_flush = time.monotonic() + self.chunk_s
        except Exception as error:
            self.stats.error = f"{type(error).__name__}: {error}"
        finally:
            try:
                self._finish()
            except Exception as error:
                self.stats.error = self.stats.error or f"{type(error).__name__}: {error}"

    def _write(self, topic: Topic, log_time_ns: int, payload: Any) -> None:
        data = topic.encode(payload)
        assert self._writer is not None
        self._writer.add_message(self._channel(topic), log_time=log_time_ns, data=data, publish_time=log_time_ns)
        s = self.stats
        s.messages += 1
        s.bytes += len(data)
        s.by_topic[topic.name] = s.by_topic.get(topic.name, 0) + 1
        s.bytes_by_topic[topic.name] = s.bytes_by_topic.get(topic.name, 0) + len(data)
        s.first_ns = log_time_ns if s.first_ns is None else min(s.first_ns, log_time_ns)
        s.last_ns = log_time_ns if s.last_ns is None else max(s.last_ns, log_time_ns)
        self.files[-1].messages += 1

    def _flush(self) -> None:
        """The open chunk to disk; a file past its size finished, and the next one begun."""
        assert self._writer is not None
        self._writer.flush()
        size = self._stream.tell()
        self.files[-1].bytes = size
        if size >= self.max_file_bytes:
            self._finish()
            self._open()
