"""Workspace registration: ``T_O^G`` from point pairs, or automatically with the UR10 (docs/algorithms.md: registration
and objects; API: /api/v1/registration/workspace).

From pairs: the caller gives N ≥ 3 (tracker {O}, global {G}) positions; the fit (planner.registration)
is accepted only when the points are not degenerate and the RMS residual (FRE) is within
``max_rms_mm`` and the leave-one-out error within ``max_loo_mm``; otherwise it is refused with its
figures and the previous transform stays. An accepted transform goes to the tracking task, the
static objects are placed again in the new {G}, and it is written atomically to ``store`` so that
the next start uses it (until then, and without a store file, the config's ``tracker_to_global``).

Automatic: the arm carrying the calibration tool (``arm``; its tracked tool body ``body``, whose
rigid-body origin is pivot-calibrated onto the TCP) visits the configured reference points through
the ordinary obstacle-aware target path. At each it waits until the arm reports ``reached``, lets
it settle, then averages ``samples`` valid tracker frames of the body (in {O}) against the TCP
position of the measured joints (in {G}). Anything that stops the arm (standby, fault, a refused
target, a lost body, a timeout) ends the run as failed, with the arm stopped where it is and the
reason reported; nothing moves by itself afterwards.

The fit (with its leave-one-out refits: N + 1 Kabsch fits) and the reachability checks of the
automatic run go to the daemon's planning worker process (armm_server/worker.py) when there is one,
so that they do not hold the event loop the arms' control tasks run on.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from planner.registration import DegenerateError, RegistrationFit, fit_registration
from planner.se3 import invert_transform

from ..arm import ArmState
from ..arms.handle import ArmHandle, ArmLeft
from ..config import RegistrationConfig
from ..tasks import JobStarter, cancel_and_wait
from ..worker import kinematics_spec

if TYPE_CHECKING:
    from ..events import EventLog
    from ..objects import ObjectRegistry
    from ..tracking import TrackingTask
    from ..worker import Worker

log = logging.getLogger("armm.registration")
#: A stored T_O^G whose tracker origin lies farther from {G}'s is not a room's: refused at start.
PLAUSIBLE_OFFSET_M = 10.0
COMPONENT = "registration"
OWNER = "registration"  # the holder's name on the arm during an automatic run


class RegistrationRefused(Exception):
    """The fit was not accepted; ``field`` names the request field at fault, ``figures`` the fit."""

    def __init__(self, field: str, message: str, figures: dict | None = None) -> None:
        super().__init__(message)
        self.field = field
        self.figures = figures or {}


def figures(fit: RegistrationFit) -> dict:
    return {
        "T_O_G": fit.T.round(9).tolist(),
        "rms_mm": round(fit.rms * 1e3, 4),
        "max_mm": round(fit.max * 1e3, 4),
        "residuals_mm": (fit.residuals * 1e3).round(4).tolist(),
        "loo_tre_rms_mm": round(fit.loo_rms * 1e3, 4),
        "loo_tre_max_mm": round(fit.loo_max * 1e3, 4),
        "rotation_error_deg": round(float(np.degrees(fit.rotation_se)), 5),
        "fle_mm": round(fit.fle * 1e3, 4),
        "predicted_tre_centroid_mm": round(fit.tre_centroid * 1e3, 4),
        "pairs": fit.n,
    }


@dataclass
class AutoRun:
    state: str = "idle"  # idle | running | done | failed | cancelled
    point: int = 0
    of: int = 0
    pairs: list[dict] = field(default_factory=list)
    error: str | None = None
    started_at: float | None = None

    def as_dict(self) -> dict:
        return {"state": self.state, "point": self.point, "of": self.of, "pairs": self.pairs, "error": self.error,
                "started_at": self.started_at}


class WorkspaceRegistration:
    """T_O^G: fitted, kept, applied. Given what it uses: the arms (the calibration arm is one), the
    tracking task (its frames, and the transform it applies), the registered objects (static ones
    are placed again in a new {G}), the event log, the System's job starter, the planning worker,
    and ``coil_live(arm)``: whether a deflection keeps that arm's coil live
    (the arm's own hold says so too, but a process arm's status reaches the daemon a period late)."""

    def __init__(self, config: RegistrationConfig, initial: np.ndarray, *, arms: Mapping[str, ArmHandle],
                 tracking: TrackingTask, objects: ObjectRegistry, events: EventLog, start_job: JobStarter,
                 coil_live: Callable[[str], bool], worker: Worker) -> None:
        self.config = config
        self.arms = arms
        self.tracking = tracking
        self.objects = objects
        self.events = events
        self.start_job = start_job
        self.coil_live = coil_live
        self.worker = worker
        self.T = np.asarray(initial, dtype=float)
        self._configured = self.T.copy()
        self.source = "config"
        # why the stored transform cannot be used: the daemon is then not ready until a registration
        # is accepted or the configuration's transform is, explicitly (use_config)
        self.unusable: str | None = None
        self.accepted_at: float | None = None
        self.last: dict | None = None  # figures of the transform in force
        self.last_refused: dict | None = None
        self.auto = AutoRun()
        self._task: asyncio.Task | None = None  # the automatic run
        self._objects_task: asyncio.Task | None = None  # static objects placed again after a new fit
        self._load()
        if config.arm in arms:  # the calibration arm's model, built when the worker starts
            worker.preload(kinematics_spec(arms[config.arm].config))

    # ---- persistence ---------------------------------------------------------------------------

    @property
    def store(self) -> Path | None:
        return None if self.config.store is None else Path(self.config.store).expanduser()

    def _load(self) -> None:
        path = self.store
        if path is None or not path.exists():
            return
        try:
            data = json.loads(path.read_text())
            T = np.array(data["T_O_G"], dtype=float)
            if T.shape != (4, 4) or not np.isfinite(T).all() or not _is_rigid(T):
                raise ValueError("T_O_G is not a rigid transform")
            offset = float(np.linalg.norm(T[:3, 3]))
            if offset > PLAUSIBLE_OFFSET_M:
                raise ValueError(f"its tracker origin is {offset:.1f} m from {{G}}'s, beyond the plausible "
                                 f"{PLAUSIBLE_OFFSET_M:g} m")
        except (OSError, ValueError, KeyError, TypeError) as exc:
            self.unusable = (f"the stored registration {path} cannot be used ({exc}): register again, or accept "
                             "the configuration's transform (POST /api/v1/registration/workspace/config)")
            self.events.emit(COMPONENT, "registration", self.unusable, logging.ERROR, path=str(path))
            return
        self.T = T
        self.source = f"stored ({data.get('source', 'unknown')})"
        self.accepted_at = data.get("accepted_at")
        self.last = data.get("figures")
        log.info("workspace registration loaded from %s", path)

    def _save(self, T: np.ndarray, source: str, accepted_at: float, result: dict) -> None:
        """Write the transform durably before it is used: temp file, fsync, atomic rename, fsync of
        the directory — a crash or a power cut leaves the old file or the new one, never half."""
        path = self.store
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        with open(tmp, "w") as file:
            json.dump({"T_O_G": T.tolist(), "source": source, "accepted_at": accepted_at, "figures": result},
                      file, indent=1)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
        directory = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(directory)
        finally:
            os.close(directory)

    # ---- fitting -------------------------------------------------------------------------------

    def as_dict(self) -> dict:
        return {"T_O_G": self.T.round(9).tolist(), "source": self.source, "accepted_at": self.accepted_at,
                "unusable": self.unusable,
                "figures": self.last, "last_refused": self.last_refused, "auto": self.auto.as_dict(),
                "limits": {"max_rms_mm": self.config.max_rms_mm, "max_loo_mm": self.config.max_loo_mm}}

    def fit(self, tracker_m: np.ndarray, global_m: np.ndarray, source: str) -> dict:
        """Fit here, and apply if acceptable; raise :class:`RegistrationRefused` otherwise (nothing
        changes). The event loop's callers use :meth:`fit_off_loop`."""
        self._check_pairs(tracker_m, source)
        try:
            fit = fit_registration(tracker_m, global_m, min_spread=self.config.min_spread_mm * 1e-3)
        except DegenerateError as exc:
            self._refused("pairs", f"degenerate point pairs: {exc}", {})
        return self._accept(fit, source)

    async def fit_off_loop(self, tracker_m: np.ndarray, global_m: np.ndarray, source: str) -> dict:
        """:meth:`fit`, the fit (its leave-one-out refits) in the planning worker's process. A worker
        that crashes or times out raises :class:`armm_server.worker.WorkerError` (nothing changes)."""
        self._check_pairs(tracker_m, source)
        try:
            fit = await self.worker.fit_registration(tracker_m, global_m, self.config.min_spread_mm * 1e-3)
        except DegenerateError as exc:
            self._refused("pairs", f"degenerate point pairs: {exc}", {})
        self._check_pairs(tracker_m, source)  # again: an automatic run may have started meanwhile
        return self._accept(fit, source)

    def _check_pairs(self, tracker_m: np.ndarray, source: str) -> None:
        if source == "pairs" and self.auto.state == "running":
            raise RegistrationRefused("pairs", "an automatic registration is running: wait for it or cancel it")
        if len(tracker_m) < self.config.min_pairs:
            self._refused("pairs", f"{len(tracker_m)} pairs: at least {self.config.min_pairs} are needed (one more "
                                   f"than the 3 a fit needs, so that a bad pair shows)", {})

    def _accept(self, fit: RegistrationFit, source: str) -> dict:
        result = figures(fit)
        if fit.unchecked:
            self._refused("pairs", f"degenerate point pairs: {fit.unchecked} of them are the only ones off a line, "
                                   f"so nothing checks them; add points off that line", result)
        if fit.rms * 1e3 > self.config.max_rms_mm:
            self._refused("pairs", f"RMS residual {fit.rms * 1e3:.3f} mm exceeds the limit "
                                   f"{self.config.max_rms_mm:g} mm", result)
        if np.isfinite(fit.loo_rms) and fit.loo_rms * 1e3 > self.config.max_loo_mm:
            self._refused("pairs", f"leave-one-out error {fit.loo_rms * 1e3:.3f} mm exceeds the limit "
                                   f"{self.config.max_loo_mm:g} mm (an outlier pair?)", result)
        self.apply(fit.T, source, result)
        return result

    def _refused(self, field_name: str, message: str, result: dict) -> None:
        self.last_refused = {"error": message, "figures": result, "at": time.time()}
        self.events.emit(COMPONENT, "registration", f"registration refused: {message}", logging.WARNING)
        raise RegistrationRefused(field_name, message, result)

    def use_config(self) -> dict:
        """Accept the configuration's ``tracker_to_global`` explicitly (after an unusable store):
        the unusable file is kept beside, renamed, and the configured transform stored instead."""
        path = self.store
        if self.unusable and path is not None and path.exists():
            kept = path.with_name(f"{path.name}.unusable-{time.strftime('%Y%m%dT%H%M%S')}")
            with contextlib.suppress(OSError):
                path.rename(kept)
        self.apply(self._configured, "config (accepted)", {})
        return self.as_dict()

    def apply(self, T: np.ndarray, source: str, result: dict) -> None:
        accepted_at = time.time()
        try:
            self._save(np.asarray(T, dtype=float), source, accepted_at, result)  # kept first: then in force
        except OSError as exc:  # a store that is a directory, a full disk: the old transform stays
            message = f"the registration store {self.store} cannot be written ({exc}); the transform in force stays"
            self.events.emit(COMPONENT, "registration", message, logging.ERROR)
            raise RegistrationRefused("store", message, result) from None
        self.unusable = None
        self.T = np.asarray(T, dtype=float)
        self.source = source
        self.accepted_at = accepted_at
        self.last = result
        self.last_refused = None
        self.tracking.set_registration(self.T)
        self.events.emit(COMPONENT, "registration",
                         f"workspace registration accepted ({source}): RMS {result.get('rms_mm')} mm, "
                         f"max {result.get('max_mm')} mm", rms_mm=result.get("rms_mm"))
        if self._objects_task is not None:
            self._objects_task.cancel()  # a newer registration: its own placement supersedes it
        self._objects_task = self.start_job("registration:objects", None, self._replace_static_objects)

    async def close(self) -> None:
        """Shutdown: an automatic run stops its arm (as cancelling it does) and ends, and so does a
        placement of the static objects still waiting for its frame."""
        await cancel_and_wait((self._task, self._objects_task))

    async def _replace_static_objects(self) -> None:
        """Static objects were fixed in the old {G}: place them again from the first frame in the new one."""
        tracking = self.tracking
        world = tracking.world.value
        version = tracking.world.version
        try:
            async with asyncio.timeout(1.0):
                version, world = await tracking.world.wait_newer(version)
        except TimeoutError:
            pass
        if world is None:
            return
        stale = self.objects.replace_static(world)
        if stale:
            self.events.emit(COMPONENT, "registration",
                             f"static objects not seen after the new registration keep their old place: "
                             f"{', '.join(stale)}; register them again", logging.WARNING, objects=stale)

    # ---- automatic -----------------------------------------------------------------------------

    def bodies_used(self) -> list[tuple[str, str]]:
        """The calibration tool's body while the automatic run samples it (TrackingTask.add_users)."""
        return [(self.config.body, "automatic registration")] if self.auto.state == "running" else []

    def start_auto(self) -> AutoRun:
        if self._task is not None and not self._task.done():
            raise RegistrationRefused("auto", "an automatic registration is already running")
        arm = self.arms.get(self.config.arm)
        if arm is None:
            raise RegistrationRefused("auto", f"registration.arm {self.config.arm!r} is not a configured arm")
        if self.coil_live(arm.name):
            raise RegistrationRefused("auto", f"{arm.name} holds the coil for a deflection: not now")
        if arm.owner is not None and arm.owner != OWNER:
            raise RegistrationRefused("auto", f"{arm.name} is held by {arm.owner}: not now")
        self.auto = AutoRun("running", 0, len(self.config.reference_points_mm), started_at=time.time())
        self._task = self.start_job("registration:auto", None, self._run_auto)
        self.events.emit(COMPONENT, "registration",
                         f"automatic registration started: {self.auto.of} points with {self.config.arm}")
        return self.auto

    def cancel_auto(self) -> bool:
        if self._task is None or self._task.done():
            return False
        self._task.cancel()
        return True

    async def _run_auto(self) -> None:
        arm = self.arms[self.config.arm]
        cfg = self.config
        tracker_points, global_points = [], []
        try:
            await arm.acquire(OWNER, "automatic registration")
            for k, point_mm in enumerate(cfg.reference_points_mm):
                self.auto.point = k + 1
                p_g = np.asarray(point_mm, dtype=float) * 1e-3
                R_g = _rotvec(cfg.tool_rotvec_rad)
                if await self._reachable(arm, p_g, R_g) is None:
                    raise RegistrationRefused("auto", f"reference point {k + 1} {list(point_mm)} mm is not reachable "
                                                      f"by {cfg.arm}")
                target = await arm.set_target(p_g, R_g, cfg.speed_mm_s * 1e-3, OWNER)
                try:
                    await arm.wait_reached(target, cfg.timeout_per_point_s)
                except ArmLeft as left:
                    raise RegistrationRefused("auto", f"{left} at reference point {k + 1}") from None
                except TimeoutError:
                    raise RegistrationRefused("auto", f"{arm.name} did not reach reference point {k + 1} in "
                                                      f"{cfg.timeout_per_point_s:g} s") from None
                await asyncio.sleep(cfg.settle_s)
                p_tcp_before = arm.kin.tcp_position()
                p_o = await self._tracked_position(cfg.body, cfg.samples)
                p_tcp = arm.kin.tcp_position()
                if arm.state != ArmState.REACHED or np.linalg.norm(p_tcp - p_tcp_before) > 0.2e-3:
                    raise RegistrationRefused("auto", f"{arm.name} moved while reference point {k + 1} was sampled "
                                                      f"({arm.state})")
                tracker_points.append(p_o)
                global_points.append(p_tcp)
                self.auto.pairs.append({"tracker_mm": (p_o * 1e3).round(4).tolist(),
                                        "global_mm": (p_tcp * 1e3).round(4).tolist()})
            await arm.standby("automatic registration: every reference point sampled")
            await self._release(arm)
            await self.fit_off_loop(np.array(tracker_points), np.array(global_points), "auto")
            self.auto.state = "done"
        except asyncio.CancelledError:
            self.auto.state = "cancelled"
            await self._stop(arm, "automatic registration cancelled")
            raise
        except Exception as exc:  # any reason at all: stop the arm, report, keep the old transform
            self.auto.state = "failed"
            self.auto.error = str(exc)
            await self._stop(arm, f"automatic registration failed: {exc}")

    async def _reachable(self, arm, p_g: np.ndarray, R_g: np.ndarray) -> np.ndarray | None:
        """The arm's IK for a reference point, in the planning worker."""
        q_current = arm.sample.q if arm.sample is not None else arm.kin.q
        return await self.worker.reachability_of(kinematics_spec(arm.config), q_current, p_g, R_g)

    async def _stop(self, arm, message: str) -> None:
        """The run ends early: the arm stands by and is free again (its state says why)."""
        with contextlib.suppress(Exception):  # already stopped (estop, fault): nothing to add
            await arm.standby(message)
        await self._release(arm)
        self.events.emit(COMPONENT, "registration", message, logging.WARNING)

    @staticmethod
    async def _release(arm) -> None:
        with contextlib.suppress(Exception):  # an arm process that is gone holds nothing
            await arm.release(OWNER)

    async def _tracked_position(self, body: str, samples: int) -> np.ndarray:
        """The mean of ``samples`` valid frames of ``body``, in {O} (undoing the transform in force)."""
        tracking = self.tracking
        T_G_O = invert_transform(tracking.T_O_G)
        seen: list[np.ndarray] = []
        version = tracking.world.version
        async with asyncio.timeout(max(2.0, 4 * samples / 120.0)):
            while len(seen) < samples:
                version, world = await tracking.world.wait_newer(version)
                state = world.bodies.get(body)
                if state is None or not state.valid:
                    continue
                seen.append(T_G_O[:3, :3] @ state.position + T_G_O[:3, 3])
        return np.mean(seen, axis=0)


def _rotvec(rotvec) -> np.ndarray:
    from planner.se3 import rotvec_to_matrix

    return rotvec_to_matrix(np.asarray(rotvec, dtype=float))


def _is_rigid(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-6) and abs(np.linalg.det(R) - 1.0) < 1e-6
                and np.allclose(T[3], [0, 0, 0, 1]))
