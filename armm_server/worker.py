"""The planning worker: the daemon's heavy pure computations, in a process of their own.

Why: the arms' control tasks, the tracking task and the API share one event loop, which must
answer every robot state within its 2 ms cycle. A deflection plan (planner.magnetics.plan_current:
≈ 40 ms of scalar Python in root finders), a registration fit with its leave-one-out refits and a
reachability check (Levenberg–Marquardt IK from up to seven seeds, for each of twelve coil rolls)
each ran on the loop's thread, or in a thread of it, and held it for tens of milliseconds.

Why a process and not a thread: these computations are Python bytecode, not numpy kernels that
release the GIL, so a thread takes the GIL from the loop for up to the interpreter's switch interval
(5 ms) at a time, as often as it likes: ``asyncio.to_thread`` moved the work, not the stall. A
process has its own interpreter and GIL; all the loop pays is pickling the arguments and the
result (tens of µs). Why 'spawn' (or 'forkserver') and never 'fork': the daemon has threads (the
drivers', the executor's), and a forked child inherits their locks in whatever state they were in.

What it does: one :class:`concurrent.futures.ProcessPoolExecutor` (``max_workers=1`` by default),
started with the daemon (:meth:`Worker.start`) and warmed up there: the worker process imports the
planner once and builds the objects named by *specs* — the fitted field map (:class:`FieldMapSpec`),
an arm's kinematic model (:class:`KinematicsSpec`) — once per process, cached under the spec itself
(a small, hashable, frozen dataclass), so a call sends the spec, never the model. Services await
:meth:`Worker.plan_deflection`, :meth:`Worker.fit_registration`, :meth:`Worker.reachability` and
:meth:`Worker.roll_search`; each call has a bounded timeout. A worker process that dies (killed, a
crash in native code) or outlives a call's timeout is replaced by a fresh one, and every call it
took down fails with :class:`WorkerCrashed` or :class:`WorkerTimeout` and an event — nothing is
retried behind the caller's back, and nothing is silently lost. :meth:`Worker.close` ends the
process (killed if it does not end in time) and waits for it: no process is left behind; a
daemon killed outright takes the worker with it (it watches the daemon's pid).
(multiprocessing's own resource-tracker process, one per daemon, stays until the daemon exits.)
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import multiprocessing
import os
import select
import signal
import threading
import time
from collections.abc import Callable, Hashable, Iterable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing.process import BaseProcess
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

import numpy as np

from drivers.threads import normal_priority
from planner.ik import inverse_kinematics
from planner.kinematics import ArmKinematics
from planner.magnetics import CurrentPlan, DeflectionModel, FieldFit, plan_current, read_field_map
from planner.registration import RegistrationFit
from planner.registration import fit_registration as _fit_registration
from planner.se3 import rotvec_to_matrix, transform_from_rotvec

from .tasks import cancel_and_wait

if TYPE_CHECKING:
    from .config import ArmConfig, FieldMapConfig
    from .events import EventLog

log = logging.getLogger("armm.worker")
COMPONENT = "worker"
T = TypeVar("T")


class WorkerError(RuntimeError):
    """A call the worker did not complete (the caller's request failed; the worker carries on)."""


class WorkerCrashed(WorkerError):
    """The worker process died while the call was queued or running; it has been restarted."""


class WorkerTimeout(WorkerError):
    """The call took longer than its bound; the worker process was restarted if it was running it."""


class WorkerUnavailable(WorkerError):
    """The worker is not running (not started, closing, or it could not be started)."""


# ---- specs: what the worker process builds once and keeps ------------------------------------

class Spec(Protocol):
    """A recipe for a big object: hashable (the cache key), cheap to pickle, ``build()`` in the worker."""

    def __hash__(self) -> int: ...

    def build(self) -> Any: ...


@dataclass(frozen=True)
class FieldMapSpec:
    """The coil's fitted 1 A field map: the measured file, scaled by ``gain``, fitted as configured."""

    path: str  # absolute: the worker process may not share the daemon's working directory
    gain: float
    representation: str
    order: int
    center_m: float

    def build(self) -> FieldFit:
        x, z, bx, bz = read_field_map(self.path)
        return FieldFit.fit(x, z, bx * self.gain, bz * self.gain, self.representation, self.order, self.center_m)


def field_map_spec(config: FieldMapConfig) -> FieldMapSpec:
    """The spec of the catheter's field map as configured (the same fit CatheterService uses)."""
    from .config import resolve_data_file  # the parent only: the worker process never imports pydantic

    return FieldMapSpec(str(resolve_data_file(config.file)), float(config.gain), config.representation,
                        int(config.order), float(config.center_mm) * 1e-3)


@dataclass(frozen=True)
class KinematicsSpec:
    """One arm's kinematic model: the UR model, its base in {G}, its tool, its joint limits."""

    model: str
    base: tuple[float, ...]  # 4×4, row-major
    tool: tuple[float, ...]  # 4×4, row-major
    lower: tuple[float, ...]  # rad
    upper: tuple[float, ...]  # rad

    @classmethod
    def of(cls, model: str, base: np.ndarray, tool: np.ndarray, lower: Sequence[float] | np.ndarray,
           upper: Sequence[float] | np.ndarray) -> KinematicsSpec:
        return cls(model, tuple(np.asarray(base, dtype=float).reshape(16).tolist()),
                   tuple(np.asarray(tool, dtype=float).reshape(16).tolist()),
                   tuple(np.asarray(lower, dtype=float).reshape(6).tolist()),
                   tuple(np.asarray(upper, dtype=float).reshape(6).tolist()))

    def build(self) -> ArmKinematics:
        return ArmKinematics(self.model, np.array(self.base).reshape(4, 4), np.array(self.tool).reshape(4, 4),
                             np.array(self.lower), np.array(self.upper))


def kinematics_spec(config: ArmConfig) -> KinematicsSpec:
    """The spec of an arm's model as configured: the same base, tool and limits as ``Arm.kin``."""
    base = transform_from_rotvec(np.asarray(config.base.position_mm, dtype=float) * 1e-3,
                                 np.asarray(config.base.rotvec_rad, dtype=float))
    tool = transform_from_rotvec(np.asarray(config.tool.offset_mm, dtype=float) * 1e-3,
                                 np.asarray(config.tool.rotvec_rad, dtype=float))
    return KinematicsSpec.of(config.model, base, tool, config.joint_lower_limits_rad, config.joint_upper_limits_rad)


# ---- pure functions (run in the worker process; importable and usable inline too) -------------

def joint_margin(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
    """How far ``q`` stays from its nearest joint limit, as a fraction of that joint's range."""
    return float(np.min(np.minimum(q - lower, upper - q) / (upper - lower)))


SAFE_MARGIN_RAD = 0.5  # a roll whose IK keeps every joint this far from its limits is safe


def choose_roll(candidates: list[tuple[float, np.ndarray, np.ndarray]], R_now: np.ndarray, lower: np.ndarray,
                upper: np.ndarray) -> tuple[float, np.ndarray, np.ndarray] | None:
    """Of the reachable rolls ``(roll, rotation, q)``, in the order tried: among those that keep
    every joint :data:`SAFE_MARGIN_RAD` from its limits, the one the coil turns least to
    reach from its present orientation ``R_now`` (no needless wrist spin beside the patient, and a
    shorter way for the planner: a turn of tens of degrees with the move can stall it); if none
    is that safe, the one furthest from the limits. Ties go to the roll listed first."""
    if not candidates:
        return None
    margins = [joint_margin(q, lower, upper) for _, _, q in candidates]
    safe = [c for c in candidates if float(np.min(np.minimum(c[2] - lower, upper - c[2]))) >= SAFE_MARGIN_RAD]
    if not safe:
        return candidates[int(np.argmax(margins))]

    def turn(c: tuple[float, np.ndarray, np.ndarray]) -> float:
        cosine = (float(np.trace(c[1] @ R_now.T)) - 1.0) / 2.0
        return math.acos(max(-1.0, min(1.0, cosine)))

    return min(safe, key=turn)


def roll_search(kin: ArmKinematics, q_current: np.ndarray, pose: np.ndarray, rolls: Iterable[float]
                ) -> tuple[float, np.ndarray, np.ndarray] | None:
    """The roll (rad) about the axis of ``pose`` (4×4; its z axis) that :func:`choose_roll` picks
    among the reachable ones, the arm at ``q_current``: (roll, rotation, q), or None when no roll
    is reachable."""
    axis = pose[:3, 2]
    candidates = []
    for roll in rolls:
        R = rotvec_to_matrix(roll * axis) @ pose[:3, :3]
        q = inverse_kinematics(kin, pose[:3, 3], R, q_current)
        if q is not None:
            candidates.append((float(roll), R, q))
    return choose_roll(candidates, kin.forward(q_current)[:3, :3], kin.q_lower, kin.q_upper)


_BUILT: dict[Hashable, Any] = {}  # in the worker process: spec → what it builds


def _built(spec: Spec) -> Any:
    try:
        return _BUILT[spec]
    except KeyError:
        value = _BUILT[spec] = spec.build()
        return value


def _initialise(preload: tuple[Spec, ...], nice: int, daemon_pid: int | None = None) -> None:
    """Each worker process, once: ignore Ctrl-C (the daemon shuts the worker down itself; a SIGINT
    to the whole process group must not look like a crash), end with the daemon, step back in the
    CPU scheduler's queue (on a busy machine the control loops win a core from a plan), then build
    what is preloaded."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if daemon_pid is not None:
        _end_with(daemon_pid)
    normal_priority()  # a real-time daemon's policy is not the worker's
    if nice:
        with contextlib.suppress(OSError):
            os.nice(nice)
    for spec in preload:
        _built(spec)


def _end_with(pid: int) -> None:
    """Exit as soon as process ``pid`` (the daemon) is gone, even killed (-9): the pool's own queues
    never tell a worker (it holds both ends of its call queue), and its parent is the forkserver,
    which a dead daemon leaves behind as long as the worker lives. A thread waits on a pidfd (Linux
    ≥ 5.3), else looks once a second."""
    try:
        pidfd = os.pidfd_open(pid)
    except (AttributeError, OSError):
        pidfd = None

    def watch() -> None:
        if pidfd is not None:
            select.select([pidfd], [], [])
        else:
            while True:
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    break
                except PermissionError:
                    pass
                time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="worker:daemon-watch", daemon=True).start()


def _ready() -> int:
    return os.getpid()


def _preload(spec: Spec) -> None:
    _built(spec)


def _plan_current(field: FieldMapSpec, model: DeflectionModel, angle: float, betas: list[float], standoff: float,
                  max_current: float) -> tuple[CurrentPlan | None, list[float]]:
    return plan_current(model, _built(field), angle, betas, standoff, max_current)


def _reachability(arm: KinematicsSpec, q_current: np.ndarray, p_g: np.ndarray, R_g: np.ndarray
                  ) -> np.ndarray | None:
    return inverse_kinematics(_built(arm), p_g, R_g, q_current)


def _roll_search(arm: KinematicsSpec, q_current: np.ndarray, pose: np.ndarray, rolls: tuple[float, ...]
                 ) -> tuple[float, np.ndarray, np.ndarray] | None:
    return roll_search(_built(arm), q_current, pose, rolls)


def _ending(code: int | None) -> str:
    if code is None:
        return "still running"
    return f"killed by signal {-code}" if code < 0 else f"exit code {code}"


# ---- the daemon's side ------------------------------------------------------------------------

class Worker:
    """The daemon's handle on its planning worker process(es); every method runs on the event loop.

    ``timeout_s`` bounds a call from its submission to its result (a call queued behind another
    counts its wait); ``start_timeout_s`` bounds a (re)start, imports and preloads included;
    ``close_timeout_s`` is how long :meth:`close` lets a running call finish before it kills;
    ``nice`` is added to the worker processes' niceness (0: as the daemon).
    """

    def __init__(self, events: EventLog | None = None, *, max_workers: int = 1, start_method: str = "spawn",
                 timeout_s: float = 10.0, start_timeout_s: float = 120.0, close_timeout_s: float = 2.0,
                 nice: int = 10, preload: Iterable[Spec] = ()) -> None:
        if start_method not in ("spawn", "forkserver"):
            raise ValueError(f"start_method must be 'spawn' or 'forkserver', not {start_method!r} (the daemon has "
                             f"threads: a forked child inherits their locks)")
        if max_workers < 1:
            raise ValueError("max_workers must be at least 1")
        self.events = events
        self.max_workers = max_workers
        self.start_method = start_method
        self.timeout_s = timeout_s
        self.start_timeout_s = start_timeout_s
        self.close_timeout_s = close_timeout_s
        self.nice = nice
        # 'forkserver': restarts fork a warm server if its preload lists "armm_server.worker"; that
        # list is global to the process (the arm processes' too), so the daemon sets it, not this
        self._context = multiprocessing.get_context(start_method)
        self._preload: dict[Spec, None] = dict.fromkeys(preload)  # an ordered set
        self._executor: ProcessPoolExecutor | None = None
        self._processes: list[BaseProcess] = []
        self._watched: list[int] = []  # sentinels the loop watches
        self._generation = 0  # one per process pool: a failure restarts only the pool it happened in
        self._starting: asyncio.Task | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closing = False
        self.state = "stopped"  # stopped | starting | ready | failed | closed
        self.last_error: str | None = None
        self.started_in_s: float | None = None
        self.calls = self.failures = self.crashes = self.timeouts = self.restarts = 0

    # ---- lifecycle ---------------------------------------------------------------------------

    def preload(self, spec: Spec) -> None:
        """Build ``spec`` in every worker process at its start (and in the running one now). A spec
        never preloaded is built at its first call, then kept all the same."""
        if spec in self._preload:
            return
        self._preload[spec] = None
        if self._executor is not None:
            with contextlib.suppress(Exception):  # a broken pool: the restart preloads it
                self._executor.submit(_preload, spec)

    @property
    def pids(self) -> list[int]:
        """The worker processes' ids (empty when not running)."""
        return [p.pid for p in self._processes if p.pid is not None]

    async def start(self) -> None:
        """Start and warm up the worker process(es); raises :class:`WorkerUnavailable` if it cannot."""
        if self._closing:
            raise WorkerUnavailable("the worker is closed")
        if self._executor is not None:
            return
        self._loop = asyncio.get_running_loop()
        if self._starting is None or self._starting.done():
            self._starting = self._loop.create_task(self._relaunch(None, [], "start", restart=False),
                                                    name="worker:start")
        await asyncio.shield(self._starting)
        if self._executor is None:
            raise WorkerUnavailable(f"the planning worker did not start: {self.last_error}")

    async def close(self) -> None:
        """End the worker: a running call has ``close_timeout_s`` to finish, then the process is
        killed; returns once every worker process has been reaped."""
        if self.state == "closed":
            return
        self._closing = True
        await cancel_and_wait([self._starting])
        executor, processes = self._executor, self._processes
        self._executor, self._processes = None, []
        self.state = "closed"
        if executor is not None:
            await self._dispose(executor, processes, grace_s=self.close_timeout_s)
            log.info("planning worker stopped (pid %s)", ", ".join(str(p.pid) for p in processes))

    async def __aenter__(self) -> Worker:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def status(self) -> dict:
        return {"state": self.state, "pids": self.pids, "start_method": self.start_method,
                "max_workers": self.max_workers, "calls": self.calls, "failures": self.failures,
                "crashes": self.crashes, "timeouts": self.timeouts, "restarts": self.restarts,
                "started_in_s": self.started_in_s, "last_error": self.last_error}

    async def _relaunch(self, old: ProcessPoolExecutor | None, processes: list[BaseProcess], reason: str,
                        restart: bool = True) -> None:
        """Replace the pool ``old`` (killed: it is dead or hung) by a fresh, warmed-up one."""
        if old is not None:
            await self._dispose(old, processes, grace_s=0.0)
            ended = ", ".join(f"{p.pid} {_ending(p.exitcode)}" for p in processes)
            reason = f"{reason}; {ended}" if ended else reason
        self.state = "starting"
        began = time.perf_counter()
        executor = ProcessPoolExecutor(self.max_workers, mp_context=self._context, initializer=_initialise,
                                       initargs=(tuple(self._preload), self.nice, os.getpid()))
        try:
            # submitting spawns the processes (a fork and an exec each): off the loop's thread
            futures = await asyncio.to_thread(lambda: [executor.submit(_ready) for _ in range(self.max_workers)])
            async with asyncio.timeout(self.start_timeout_s):
                await asyncio.gather(*(asyncio.wrap_future(f) for f in futures))
        except BaseException as exc:
            started = list(getattr(executor, "_processes", None) or {})
            await self._dispose(executor, self._processes_of(executor), grace_s=0.0)
            if isinstance(exc, asyncio.CancelledError):
                raise
            self.state = "failed"
            self.last_error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            self._emit(f"planning worker did not start ({reason}): {self.last_error}", logging.ERROR,
                       kind="fault", pids=started)
            return
        self._executor = executor
        self._processes = self._processes_of(executor)
        self._watch(self._processes, self._generation)
        self.started_in_s = round(time.perf_counter() - began, 3)
        self.state = "ready"
        self.restarts += restart
        self._emit(f"planning worker {'restarted' if restart else 'started'} ({reason}): pid "
                   f"{', '.join(map(str, self.pids))}, warm in {self.started_in_s:.2f} s",
                   logging.WARNING if restart else logging.INFO, kind="fault" if restart else "lifecycle",
                   pids=self.pids, started_in_s=self.started_in_s)

    @staticmethod
    def _processes_of(executor: ProcessPoolExecutor) -> list[BaseProcess]:
        # the executor keeps its processes privately (stable since 3.2); needed to watch and to kill them
        return list((getattr(executor, "_processes", None) or {}).values())

    def _watch(self, processes: list[BaseProcess], generation: int) -> None:
        """A worker process that dies while idle is noticed (and replaced) at once, not at the next call."""
        assert self._loop is not None
        for p in processes:
            try:
                self._loop.add_reader(p.sentinel, self._exited, p, generation)
            except (NotImplementedError, ValueError, OSError):  # a loop without add_reader: noticed at the next call
                continue
            self._watched.append(p.sentinel)

    def _unwatch(self) -> None:
        if self._loop is not None:
            for fd in self._watched:
                with contextlib.suppress(Exception):
                    self._loop.remove_reader(fd)
        self._watched = []

    def _exited(self, process: BaseProcess, generation: int) -> None:
        with contextlib.suppress(Exception):
            assert self._loop is not None
            self._loop.remove_reader(process.sentinel)
        if self._closing or generation != self._generation:
            return
        self._restart(generation, f"worker process {process.pid} died", crashed=True)

    def _restart(self, generation: int, reason: str, crashed: bool = False) -> None:
        """Replace the pool of ``generation`` (once, whoever notices first); the event says why."""
        if self._closing or generation != self._generation or self._loop is None:
            return
        if self._starting is not None and not self._starting.done():
            return
        self.crashes += crashed
        self._generation += 1
        old, processes = self._executor, self._processes
        self._executor, self._processes = None, []
        self._unwatch()
        self.state = "starting"
        self.last_error = reason
        self._emit(f"planning worker: {reason}; restarting it", logging.ERROR, kind="fault")
        self._starting = self._loop.create_task(self._relaunch(old, processes, reason), name="worker:restart")

    async def _dispose(self, executor: ProcessPoolExecutor, processes: list[BaseProcess], grace_s: float) -> None:
        """Shut ``executor`` down and reap its processes: they have ``grace_s`` to finish what they
        run, then they are killed. Blocking joins run in a thread, shielded: a cancelled close
        still ends them."""
        self._unwatch()

        def stop() -> None:
            # the manager thread fails the calls still pending (BrokenProcessPool) once a process
            # is killed, and ends once every process has; shutdown() forgets it, so keep it
            thread = getattr(executor, "_executor_manager_thread", None)
            if grace_s > 0:  # a clean end: each process exits after the call it runs
                executor.shutdown(wait=False, cancel_futures=True)
                deadline = time.monotonic() + grace_s
                for p in processes:
                    p.join(max(0.0, deadline - time.monotonic()))
            for p in processes:
                if p.is_alive():
                    p.kill()
            for p in processes:
                p.join(5.0)
            executor.shutdown(wait=False)
            if thread is not None:
                thread.join(5.0)

        await asyncio.shield(asyncio.to_thread(stop))

    # ---- calls -------------------------------------------------------------------------------

    async def _ready(self) -> tuple[ProcessPoolExecutor, int]:
        attempted = False
        while True:
            if self._closing:
                raise WorkerUnavailable("the planning worker is shutting down")
            task = self._starting
            if task is not None and not task.done():
                await asyncio.shield(task)
                continue
            if self._executor is not None:
                return self._executor, self._generation
            if self.state == "stopped":
                raise WorkerUnavailable("the planning worker is not started")
            if attempted:
                raise WorkerUnavailable(f"the planning worker could not be restarted: {self.last_error}")
            attempted = True  # it failed to (re)start before: try once more for this call
            self._restart(self._generation, f"restarting after a failed start ({self.last_error})")

    def _who_died(self) -> str:
        """The worker processes found dead, by pid (whichever path noticed first says the same)."""
        dead = [str(p.pid) for p in self._processes if not p.is_alive()]
        return f"worker process {', '.join(dead)}" if dead else "a worker process"

    def _submit(self, executor: ProcessPoolExecutor, fn: Callable[..., T], args: tuple) -> Future[T] | None:
        try:
            return executor.submit(fn, *args)
        except (BrokenProcessPool, RuntimeError):  # it died while idle, before its sentinel was read
            return None

    async def call(self, fn: Callable[..., T], *args: Any, timeout_s: float | None = None, what: str | None = None
                   ) -> T:
        """``fn(*args)`` in the worker (``fn`` a module-level function, the arguments picklable).
        What ``fn`` raises is raised here; a crash or a timeout raises :class:`WorkerError`. The
        bound ``timeout_s`` runs from the submission; a call arriving during a restart first waits
        for it (itself bounded by ``start_timeout_s``)."""
        what = what or getattr(fn, "__name__", "call")
        timeout = self.timeout_s if timeout_s is None else timeout_s
        executor, generation = await self._ready()
        future = self._submit(executor, fn, args)
        if future is None:
            self._restart(generation, f"{self._who_died()} died", crashed=True)
            executor, generation = await self._ready()
            future = self._submit(executor, fn, args)
            if future is None:
                raise WorkerUnavailable("the planning worker died again at once")
        self.calls += 1
        try:
            return await asyncio.wait_for(asyncio.wrap_future(future), timeout)
        except TimeoutError:
            self.failures += 1
            self.timeouts += 1
            message = f"{what} did not finish in {timeout:g} s"
            self._emit(f"planning worker: {message}; the call failed", logging.ERROR, kind="fault", call=what)
            if not future.cancel():  # the process is busy with it: a fresh one takes the next call
                self._restart(generation, message)
            raise WorkerTimeout(f"{message}: the planning worker was restarted") from None
        except asyncio.CancelledError:
            task = asyncio.current_task()
            if future.cancelled() and task is not None and task.cancelling() == 0:  # dropped by close, not by us
                self.failures += 1
                raise WorkerUnavailable(f"{what}: the planning worker shut down before running it") from None
            raise
        except BrokenProcessPool as exc:
            self.failures += 1
            if self._closing:
                raise WorkerUnavailable(f"{what}: the planning worker shut down during the call") from exc
            self._emit(f"planning worker: {what} failed, the worker process died", logging.ERROR, kind="fault",
                       call=what)
            self._restart(generation, f"{self._who_died()} died during a call", crashed=True)
            raise WorkerCrashed(f"{what}: the planning worker process died during the call (it is restarted; ask "
                                f"again)") from exc

    async def plan_deflection(self, field: FieldMapSpec, model: DeflectionModel, angle: float, betas: list[float],
                              standoff: float, max_current: float, *, timeout_s: float | None = None
                              ) -> tuple[CurrentPlan | None, list[float]]:
        """planner.magnetics.plan_current with the field map of ``field`` (built once per worker)."""
        return await self.call(_plan_current, field, model, float(angle), [float(b) for b in betas], float(standoff),
                               float(max_current), timeout_s=timeout_s, what="deflection plan")

    async def fit_registration(self, source: np.ndarray, target: np.ndarray, min_spread: float = 0.01, *,
                               timeout_s: float | None = None) -> RegistrationFit:
        """planner.registration.fit_registration (its DegenerateError is raised here)."""
        return await self.call(_fit_registration, np.asarray(source, dtype=float), np.asarray(target, dtype=float),
                               float(min_spread), timeout_s=timeout_s, what="registration fit")

    async def reachability(self, model: str, base: np.ndarray, tool: np.ndarray, lower: Sequence[float] | np.ndarray,
                           upper: Sequence[float] | np.ndarray, q_current: np.ndarray, p_g: np.ndarray,
                           R_g: np.ndarray, *, timeout_s: float | None = None) -> np.ndarray | None:
        """A joint configuration within the limits putting the TCP at (p_g, R_g) — IK from
        ``q_current``, then the standard seeds (planner.ik.inverse_kinematics, what
        ``Arm.solve_reachability`` does) — or None when out of reach."""
        return await self.reachability_of(KinematicsSpec.of(model, base, tool, lower, upper), q_current, p_g, R_g,
                                          timeout_s=timeout_s)

    async def reachability_of(self, arm: KinematicsSpec, q_current: np.ndarray, p_g: np.ndarray, R_g: np.ndarray,
                              *, timeout_s: float | None = None) -> np.ndarray | None:
        return await self.call(_reachability, arm, np.asarray(q_current, dtype=float), np.asarray(p_g, dtype=float),
                               np.asarray(R_g, dtype=float), timeout_s=timeout_s, what="reachability")

    async def roll_search(self, arm: KinematicsSpec, q_current: np.ndarray, pose: np.ndarray, rolls: Iterable[float],
                          *, timeout_s: float | None = None) -> tuple[float, np.ndarray, np.ndarray] | None:
        """:func:`roll_search` in the worker: the whole search is one call, not one per roll."""
        return await self.call(_roll_search, arm, np.asarray(q_current, dtype=float), np.asarray(pose, dtype=float),
                               tuple(float(r) for r in rolls), timeout_s=timeout_s, what="coil roll search")

    # ---- events ------------------------------------------------------------------------------

    def _emit(self, message: str, level: int = logging.INFO, kind: str = "lifecycle", **data: Any) -> None:
        """Restarts, failures and refusals are events; the ordinary first start is the log's alone (the
        daemon's own "daemon started" / "daemon stopped" bracket its lifetime in the events)."""
        if self.events is not None and not (kind == "lifecycle" and level <= logging.INFO):
            self.events.emit(COMPONENT, kind, message, level, **data)
        else:
            log.log(level, message)

