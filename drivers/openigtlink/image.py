"""B-mode frames from a scanner over OpenIGTLink: a client of IMAGE messages, as PLUS serves them.

PLUS (and the simulated scanner, simulators/ultrasound_server.py) is an OpenIGTLink server; this
driver connects to it, reads every message, keeps the IMAGE messages of its ``device`` (others —
PLUS's TRANSFORMs, a STATUS — are read and passed over) and hands the newest frame on: a reader
that falls behind gets the latest and the ones it skipped are counted. The protocol's header
(58 bytes: version, type, device, timestamp, body size, CRC-64) is read here on asyncio streams;
the body is decoded by pyigtl's ImageMessage (its client polls in threads, which the daemon's
event loop does without). The CRC is checked: a corrupted frame is dropped and counted
(``missed``). The link is lost when no frame came for ``lost_after_s``, and the driver reconnects
with a backoff, as the arms' and the tracker's do.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct
import time

import numpy as np
import pyigtl
from pyigtl.messages import CRC64

from ..base import LinkHealth, LinkState, UltrasoundDriver, UltrasoundFrame
from ..config import OpenIGTLinkImageDriverConfig
from ..latest import Latest, LatestReader
from ..reconnect import Backoff

log = logging.getLogger("armm.drivers.openigtlink")
HEADER = struct.Struct("> H 12s 20s II Q Q")


class OpenIGTLinkImageDriver(UltrasoundDriver):
    def __init__(self, config: OpenIGTLinkImageDriverConfig, context: object = None) -> None:
        self.config = config
        self.link = LinkHealth()
        self._frames: Latest[UltrasoundFrame] = Latest()
        self._reader = LatestReader(self._frames, self.link)
        self._task: asyncio.Task | None = None
        self._frame_number = 0
        self._last_frame = time.monotonic()

    async def connect(self) -> None:
        """Start the link (a scanner not yet up is retried in the background, not waited for)."""
        self.link.set(LinkState.CONNECTING)
        self._task = asyncio.create_task(self._run(), name="openigtlink:image")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        self.link.set(LinkState.DISCONNECTED)

    async def next_frame(self) -> UltrasoundFrame:
        return await self._reader.next()

    # ---- the link ----------------------------------------------------------------------------------

    async def _run(self) -> None:
        backoff = Backoff(self.config.reconnect_s, 5.0)
        while True:
            try:
                async with asyncio.timeout(2.0):
                    reader, writer = await asyncio.open_connection(self.config.host, self.config.port)
            except (OSError, TimeoutError) as error:
                self.link.set(LinkState.RECONNECTING if self.link.connects else LinkState.CONNECTING,
                              f"{self.config.host}:{self.config.port}: {error or type(error).__name__}")
                await asyncio.sleep(backoff.next())
                continue
            try:
                self._last_frame = time.monotonic()
                await self._read_messages(reader, backoff)
            except (OSError, asyncio.IncompleteReadError, ValueError, TimeoutError) as error:
                self.link.set(LinkState.LOST, f"{type(error).__name__}: {error}")
            finally:
                writer.close()
                with contextlib.suppress(OSError):
                    await writer.wait_closed()
            await asyncio.sleep(backoff.next())

    async def _read_messages(self, reader: asyncio.StreamReader, backoff: Backoff) -> None:
        cfg = self.config
        while True:
            # asyncio.timeout, not wait_for: 3.11's wait_for can swallow a cancellation that meets a
            # read completing, and a frame every 50 ms meets one sooner or later (the driver then
            # never closed)
            async with asyncio.timeout(cfg.lost_after_s):
                header = await reader.readexactly(HEADER.size)
            _version, kind, device, seconds, fraction, size, crc = HEADER.unpack(header)
            if size > cfg.max_frame_bytes:
                raise ValueError(f"a {size}-byte message: more than max_frame_bytes ({cfg.max_frame_bytes})")
            async with asyncio.timeout(cfg.lost_after_s):
                body = await reader.readexactly(size)
            kind_name = kind.rstrip(b"\0 ").decode(errors="replace")
            device_name = device.rstrip(b"\0 ").decode(errors="replace")
            if kind_name != "IMAGE" or device_name != cfg.device:
                if time.monotonic() - self._last_frame > cfg.lost_after_s:
                    raise TimeoutError(f"no IMAGE {cfg.device!r} for {cfg.lost_after_s:g} s")
                continue
            if CRC64(body) != crc:
                self.link.missed += 1
                continue
            message = pyigtl.ImageMessage()
            message.unpack(pyigtl.MessageBase.parse_header(header), body)
            image = np.asarray(message.image)
            if image.ndim == 3:  # (k, j, i): one slice of a 2-D image
                image = image[0]
            if image.ndim != 2 or image.dtype != np.uint8:
                raise ValueError(f"IMAGE {cfg.device!r} is {image.dtype} {image.shape}: "
                                 "a B-mode frame is 8-bit and 2-D")
            self._frame_number += 1
            self.link.received += 1
            now = time.monotonic()
            self._last_frame = now
            if self.link.set(LinkState.CONNECTED):
                backoff.reset()
            stamp = seconds + fraction / 2**32
            self._frames.publish(UltrasoundFrame(np.ascontiguousarray(image), stamp, time.monotonic_ns(),
                                                 self._frame_number))
