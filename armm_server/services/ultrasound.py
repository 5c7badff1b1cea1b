"""The ultrasound view: the scanner's frames, the catheter's tip found in them, in {G}.

Given the configuration, the scanner's driver (its B-mode frames: OpenIGTLink IMAGE from PLUS,
or the simulated scanner), the arms (the probe's pose is its arm's TCP), a source of the tip's
predicted pose (the catheter service's plan, when there is one) and the event log.

Each frame is kept with the probe's pose when it arrived (the TCP from the arm's measured joints:
what maps its pixels to {G} through ImageToProbe). The tip is looked for in every frame, on a
worker thread (OpenCV releases the GIL; the event loop never waits on it): around the predicted
tip when it is within reach of the image plane, else over the whole frame. The detection is
published as it is, found or not, with its score, its brightness and, when found, its pixel and
its point in {G}; the moment it is found, and the moment it is lost, are events. A frame goes
to PNG only when someone asks for it (the API, the console's stream).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from drivers.base import LinkState, UltrasoundDriver, UltrasoundFrame
from drivers.latest import Latest
from planner.ultrasound import TipDetection, detect_tip, global_to_pixel, pixel_to_global, tip_template

if TYPE_CHECKING:
    from ..arms.handle import ArmHandle
    from ..config import UltrasoundConfig
    from ..events import EventLog

COMPONENT = "ultrasound"
_FWHM = 2.0 * math.sqrt(2.0 * math.log(2.0))
PREDICTION_REACH_MM = 10.0  # a predicted tip farther than this from the image plane is no guide


@dataclass(frozen=True)
class UltrasoundView:
    """One frame, the probe's pose it was taken from (4×4 in {G}, m), and what was found in it."""

    frame: UltrasoundFrame
    probe_pose: np.ndarray
    detection: TipDetection
    predicted_px: tuple[float, float] | None
    tip_m: np.ndarray | None  # the found tip in {G}
    detect_s: float


class UltrasoundService:
    def __init__(self, config: UltrasoundConfig, driver: UltrasoundDriver, arms: Mapping[str, ArmHandle],
                 predicted_tip: Callable[[], np.ndarray | None], events: EventLog) -> None:
        self.config = config
        self.driver = driver
        self.arms = arms
        self.predicted_tip = predicted_tip
        self.events = events
        self.image_to_probe = np.array(config.image_to_probe, dtype=float)
        # a pixel's size along the image's columns (u) and rows (v), mm
        self.pixel_mm = (float(np.linalg.norm(self.image_to_probe[:3, 0])),
                         float(np.linalg.norm(self.image_to_probe[:3, 1])))
        d = config.detection
        su, sv = self.pixel_mm
        self.template = tip_template((d.axial_fwhm_mm / _FWHM / sv, d.lateral_fwhm_mm / _FWHM / su),
                                     (d.tip_radius_mm / sv, d.tip_radius_mm / su))
        self.search_px = max(4, round(d.search_mm / min(su, sv)))
        self.view: Latest[UltrasoundView] = Latest()
        self.frames = 0
        self.found = 0
        self._was_found: bool | None = None
        self._link_state = LinkState.DISCONNECTED

    # ---- the task ----------------------------------------------------------------------------------

    async def run(self) -> None:
        await self.driver.connect()
        try:
            while True:
                try:
                    async with asyncio.timeout(1.0):
                        frame = await self.driver.next_frame()
                except TimeoutError:
                    self._watch_link()
                    continue
                self._watch_link()
                await self._take(frame)
        finally:
            with contextlib.suppress(Exception):
                await self.driver.close()

    def _watch_link(self) -> None:
        link = self.driver.link
        if link.state != self._link_state:
            self._link_state = link.state
            level = logging.INFO if link.state == LinkState.CONNECTED else logging.WARNING
            self.events.emit(COMPONENT, "link", f"ultrasound scanner {link.state}"
                             + (f": {link.last_error}" if link.state != LinkState.CONNECTED and link.last_error
                                else ""), level)

    async def _take(self, frame: UltrasoundFrame) -> None:
        arm = self.arms[self.config.arm]
        probe_pose = arm.kin.tcp_pose().copy()
        predicted = self._predicted_px(probe_pose, frame.image.shape)
        d = self.config.detection
        started = time.perf_counter()
        detection = await asyncio.to_thread(detect_tip, frame.image, self.template, predicted,
                                            self.search_px, d.min_score, d.min_brightness)
        tip = None if not detection.found else pixel_to_global(self.image_to_probe, probe_pose, detection.u,
                                                                 detection.v)
        self.frames += 1
        self.found += int(detection.found)
        self.view.publish(UltrasoundView(frame, probe_pose, detection, predicted, tip, time.perf_counter() - started))
        if detection.found != self._was_found:
            if detection.found:
                assert tip is not None
                self.events.emit(COMPONENT, "tip", "catheter tip found in the ultrasound image at "
                                 f"({', '.join(f'{v * 1e3:.1f}' for v in tip)}) mm, score {detection.score:.2f}")
            elif self._was_found:
                self.events.emit(COMPONENT, "tip", "catheter tip no longer found in the ultrasound image "
                                 f"(score {detection.score:.2f}, brightness {detection.brightness:.0f})",
                                 logging.WARNING)
            self._was_found = detection.found

    def _predicted_px(self, probe_pose: np.ndarray, shape: tuple[int, ...]) -> tuple[float, float] | None:
        pose = self.predicted_tip()
        if pose is None:
            return None
        u, v, off_plane_mm = global_to_pixel(self.image_to_probe, probe_pose, np.asarray(pose)[:3, 3])
        if abs(off_plane_mm) > PREDICTION_REACH_MM:
            return None
        rows, cols = shape[:2]
        if not (-self.search_px <= u < cols + self.search_px and -self.search_px <= v < rows + self.search_px):
            return None
        return u, v

    # ---- views -------------------------------------------------------------------------------------

    def tip(self) -> dict | None:
        """The latest detection (None before the first frame)."""
        view = self.view.value
        if view is None:
            return None
        d = view.detection
        out: dict[str, Any] = {
            "found": d.found, "score": round(d.score, 4), "brightness": round(d.brightness, 1),
            "frame_number": view.frame.frame_number,
            "age_s": round((time.monotonic_ns() - view.frame.arrival_ns) / 1e9, 3),
            "searched": "predicted" if view.predicted_px is not None else "whole frame",
            "window_px": list(d.window), "detect_ms": round(view.detect_s * 1e3, 2),
            "pixel": None, "position_mm": None}
        if d.found and view.tip_m is not None:
            out["pixel"] = [round(d.u, 3), round(d.v, 3)]
            out["position_mm"] = (view.tip_m * 1e3).round(3).tolist()
        if view.predicted_px is not None:
            out["predicted_pixel"] = [round(v, 2) for v in view.predicted_px]
        return out

    def status(self) -> dict:
        view = self.view.value
        return {"enabled": True, "arm": self.config.arm, "link": self.driver.link.as_dict(),
                "frames": self.frames, "found": self.found,
                "image": None if view is None else {"rows": int(view.frame.image.shape[0]),
                                                    "columns": int(view.frame.image.shape[1])},
                "pixel_mm": [round(v, 6) for v in self.pixel_mm], "image_to_probe": self.config.image_to_probe,
                "tip": self.tip()}

    def png(self, annotate: bool = False) -> bytes | None:
        """The latest frame as PNG; ``annotate``: the detected tip circled, the searched window drawn."""
        view = self.view.value
        if view is None:
            return None
        image = view.frame.image
        if annotate:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            u0, v0, u1, v1 = view.detection.window
            cv2.rectangle(image, (u0, v0), (u1 - 1, v1 - 1), (90, 90, 90), 1)
            if view.detection.found:
                radius = max(6, round(2.5 * self.config.detection.tip_radius_mm / min(self.pixel_mm)))
                centre = (round(view.detection.u), round(view.detection.v))
                cv2.circle(image, centre, radius, (60, 200, 255), 2, lineType=cv2.LINE_AA)
        ok, encoded = cv2.imencode(".png", image)
        return encoded.tobytes() if ok else None
