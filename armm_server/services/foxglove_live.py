"""Foxglove live: the recording's topics served over the Foxglove WebSocket protocol.

Foxglove or Lichtblick connects (*Open connection* → ``ws://127.0.0.1:8765``) and sees every
topic of the configured groups (``foxglove.topics``) as a recording has them — the same encoders
(recording_topics.py), the same Foxglove well-known messages for the 3D view — as they happen.
The server is the ``foxglove-sdk`` package's (its Rust WebSocket server on threads of its own,
with its own :class:`foxglove.Context`, so nothing else the process logs reaches it). Every
channel is advertised at start; a message is encoded only for a topic some client subscribes to
(the SDK's listener says which), on a thread of its own at SCHED_IDLE (as the recording's writer): nobody
watching costs the daemon nothing, a watcher costs the encoding, never the event loop's or an
arm loop's time. A client that reads slower than the topics come loses its oldest messages (the
SDK's per-client backlog, ``foxglove.client_backlog``) instead of slowing anyone; a message the
encoder's queue has no room for is dropped and counted (``dropped``, an event).

The protocol has no authentication: the server listens on loopback unless configured otherwise.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from .mcap_file import Topic, run_in_background

if TYPE_CHECKING:
    from ..config import FoxgloveConfig
    from ..events import EventLog

COMPONENT = "foxglove"
log = logging.getLogger("armm.foxglove")


class FoxgloveLive:
    """Given the configuration, the topics to serve, and the event log."""

    def __init__(self, config: FoxgloveConfig, topics: Iterable[Topic], events: EventLog) -> None:
        self.config = config
        self.topics = {t.name: t for t in topics}
        self.events = events
        self.queue: queue.Queue[tuple[Topic, int, Any] | None] = queue.Queue(config.queue_limit)
        self.subscribers: dict[str, set[int]] = {}  # topic → clients subscribed (the SDK's listener keeps it)
        self.sent = 0
        self.dropped = 0
        self._channels: dict[str, Any] = {}
        self._server: Any = None
        self._context: Any = None
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    # ---- lifetime --------------------------------------------------------------------------------

    async def run(self) -> None:
        """The server, until cancelled (a supervised task of the daemon's)."""
        try:
            self.start()
        except Exception as error:  # the SDK's error for an address in use is a RuntimeError
            self.events.emit(COMPONENT, "link", f"Foxglove live not served: cannot listen on "
                             f"{self.config.host}:{self.config.port} ({error})", logging.ERROR)
            return
        try:
            await asyncio.Event().wait()
        finally:
            await self.stop()

    def start(self) -> None:
        import foxglove

        context = self._context = foxglove.Context()  # kept: a context dropped takes its channels with it
        for topic in self.topics.values():
            schema = foxglove.Schema(name=topic.schema_name, encoding=topic.schema_encoding, data=topic.schema_data)
            self._channels[topic.name] = foxglove.Channel(topic.name, schema=schema,
                                                          message_encoding=topic.message_encoding, context=context)
        self._server = foxglove.start_server(name="armm", host=self.config.host, port=self.config.port,
                                             server_listener=_Listener(self), context=context,
                                             message_backlog_size=self.config.client_backlog)
        self._thread = threading.Thread(target=self._run, name="armm:foxglove", daemon=True)
        self._thread.start()
        self.events.emit(COMPONENT, "lifecycle", f"Foxglove live on ws://{self.config.host}:{self.port} "
                         f"({len(self.topics)} topics)")

    @property
    def port(self) -> int:
        return 0 if self._server is None else int(self._server.port)

    async def stop(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None
        if self._thread is not None:
            self.queue.put(None)
            self._thread.join(5.0)
            self._thread = None

    # ---- from the recorder (on the event loop) ---------------------------------------------------

    def wants(self, topic_name: str) -> bool:
        """Some client subscribes to this topic now."""
        return bool(self.subscribers.get(topic_name))

    def put(self, topic: Topic, log_time_ns: int, payload: Any) -> None:
        if topic.name not in self._channels:
            return
        try:
            self.queue.put_nowait((topic, log_time_ns, payload))
        except queue.Full:
            self.dropped += 1

    def status(self) -> dict:
        clients = set().union(*self.subscribers.values()) if self.subscribers else set()
        return {"port": self.port, "clients": len(clients), "sent": self.sent, "dropped": self.dropped,
                "subscribed": sorted(t for t, c in self.subscribers.items() if c)}

    # ---- the encoding thread ---------------------------------------------------------------------

    def _run(self) -> None:
        run_in_background(threading.get_native_id(), self.config.encoder_nice, self.config.encoder_idle)
        while True:
            item = self.queue.get()
            if item is None:
                return
            topic, log_time_ns, payload = item
            try:
                self._channels[topic.name].log(topic.encode(payload), log_time=log_time_ns)
                self.sent += 1
            except Exception:  # one bad payload must not end the stream
                log.exception("Foxglove live: %s not sent", topic.name)

    # ---- the SDK's listener (its threads) --------------------------------------------------------

    def _subscribed(self, client: int, topic: str, on: bool) -> None:
        with self._lock:
            clients = set(self.subscribers.get(topic, ()))
            (clients.add if on else clients.discard)(client)
            self.subscribers = {**self.subscribers, topic: clients}  # replaced, never mutated: read unlocked


class _Listener:
    """The SDK's ``ServerListener``: which client subscribes to what."""

    def __init__(self, live: FoxgloveLive) -> None:
        self.live = live

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.live._subscribed(client.id, channel.topic, True)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self.live._subscribed(client.id, channel.topic, False)
