"""A kinematic model of a UR controller: what speedj does to the joints, tick by tick.

Protocol-free on purpose: the in-process simulated arm drives it directly, and the RTDE simulator
wraps the very same core. Each :meth:`URControllerModel.tick` is one controller cycle
(2 ms on e-Series, 8 ms on CB3):

- speedj ramps every joint's velocity towards its target at the commanded acceleration, then the
  hardware joint speed limit and the speed slider (speed scaling) apply, then q integrates;
- a joint leaving its position limits raises a protective stop: velocities drop to zero and
  commands are ignored until :meth:`unlock_protective_stop`;
- a watchdog stops the arm (at the stop deceleration) when no command came for ``watchdog_s``.

Thread-safe: commands and ticks may come from different threads (the embedded simulation ticks
in a thread of its own); one lock serialises them.

Not modelled: dynamics and payload, tracking error of the joint servos, singularity protection,
the safety system's TCP/elbow limits, brakes and power states (a later simulator adds those).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from planner.kinematics import UR_MODELS


@dataclass(frozen=True, slots=True)
class ControllerState:
    q: np.ndarray
    qd: np.ndarray
    qd_target: np.ndarray
    time_s: float  # controller time since start
    protective_stop: bool
    speed_scaling: float


class URControllerModel:
    def __init__(
        self,
        model: str,
        q0: np.ndarray,
        rate_hz: float,
        q_lower: np.ndarray | None = None,
        q_upper: np.ndarray | None = None,
        watchdog_s: float = 0.1,
        stop_acceleration: float = 4.0,
    ) -> None:
        params = UR_MODELS[model]
        self.model = model
        self.dt = 1.0 / rate_hz
        # The joint state is kept in lists of floats: a cycle is a dozen operations on 6 numbers,
        # where each numpy call costs more than the arithmetic (≈ 100 → 15 µs a cycle, and a
        # simulated room ticks two arms at 500 Hz). The arrays are views for readers.
        self.max_speed = np.array(params.max_joint_speed)
        self._max_speed = self.max_speed.tolist()
        self.q = np.array(q0, dtype=float)
        self.qd = np.zeros(6)
        self.qd_target = np.zeros(6)
        self.acceleration = stop_acceleration
        self.q_lower = np.full(6, -2 * np.pi) if q_lower is None else np.asarray(q_lower, dtype=float)
        self.q_upper = np.full(6, 2 * np.pi) if q_upper is None else np.asarray(q_upper, dtype=float)
        self._q_lower, self._q_upper = self.q_lower.tolist(), self.q_upper.tolist()
        self.watchdog_s = watchdog_s
        self.stop_acceleration = stop_acceleration
        self.speed_scaling = 1.0
        self.protective_stop = False
        self.protective_stop_reason: str | None = None
        self.time_s = 0.0
        self._last_command_s = 0.0
        self.ticks = 0
        self._lock = threading.Lock()

    @property
    def q(self) -> np.ndarray:
        return np.array(self._q)

    @q.setter
    def q(self, value: np.ndarray) -> None:
        self._q = np.asarray(value, dtype=float).tolist()

    @property
    def qd(self) -> np.ndarray:
        return np.array(self._qd)

    @qd.setter
    def qd(self, value: np.ndarray) -> None:
        self._qd = np.asarray(value, dtype=float).tolist()

    @property
    def qd_target(self) -> np.ndarray:
        return np.array(self._qd_target)

    @qd_target.setter
    def qd_target(self, value: np.ndarray) -> None:
        self._qd_target = np.asarray(value, dtype=float).tolist()

    def q_list(self) -> list[float]:
        """The joint angles as floats (no array built), for a publisher that packs them."""
        return list(self._q)

    def qd_list(self) -> list[float]:
        return list(self._qd)

    def qd_target_list(self) -> list[float]:
        return list(self._qd_target)

    def speedj(self, qd: np.ndarray | list[float], acceleration: float) -> None:
        """Ramp to ``qd`` at ``acceleration``: the URScript speedj, re-issued every cycle (in
        floats: every controller period takes one)."""
        target = [float(v) for v in (qd.tolist() if isinstance(qd, np.ndarray) else qd)]
        with self._lock:
            if self.protective_stop:
                return
            if len(target) != 6 or not all(map(math.isfinite, target)) or not math.isfinite(acceleration) \
                    or acceleration <= 0:
                self._protective_stop("invalid speedj arguments")
                return
            self._qd_target = target
            self.acceleration = float(acceleration)
            self._last_command_s = self.time_s

    def stopj(self, acceleration: float | None = None) -> None:
        with self._lock:
            self._qd_target = [0.0] * 6
            self.acceleration = self.stop_acceleration if acceleration is None else float(acceleration)
            self._last_command_s = self.time_s

    def trigger_protective_stop(self, reason: str) -> None:
        with self._lock:
            self._protective_stop(reason)

    def _protective_stop(self, reason: str) -> None:
        self.protective_stop = True
        self.protective_stop_reason = reason
        self.qd = np.zeros(6)
        self.qd_target = np.zeros(6)

    def unlock_protective_stop(self) -> None:
        with self._lock:
            self.protective_stop = False
            self.protective_stop_reason = None

    def tick(self, periods: int = 1) -> ControllerState:
        """Advance ``periods`` controller cycles (a real controller never skips its physics: a
        simulator that woke late catches up here, with the command it held) and return the state."""
        with self._lock:
            self._cycles(periods)
            return self.state()

    def advance(self, periods: int = 1) -> None:
        """:meth:`tick` without building the state (a publisher reads what it packs)."""
        with self._lock:
            self._cycles(periods)

    def _cycles(self, periods: int) -> None:
        # the missed periods sent no state to answer: they do not count against the watchdog
        self._last_command_s += (periods - 1) * self.dt
        for _ in range(max(1, periods)):
            self._advance()

    def _advance(self) -> None:
        dt = self.dt
        self.time_s += dt
        self.ticks += 1
        target = self._qd_target
        if self.time_s - self._last_command_s > self.watchdog_s and any(v != 0.0 for v in target):
            target = self._qd_target = [0.0] * 6
            self.acceleration = self.stop_acceleration
        if self.protective_stop:
            return
        step = self.acceleration * dt
        scaling = self.speed_scaling
        qd, q_next = [], []
        for v, t, v_max, q in zip(self._qd, target, self._max_speed, self._q, strict=True):
            wanted = t * scaling  # the speed slider, then the joint's speed limit
            if wanted > v_max:
                wanted = v_max
            elif wanted < -v_max:
                wanted = -v_max
            change = wanted - v  # ramped at the commanded acceleration
            if change > step:
                change = step
            elif change < -step:
                change = -step
            v += change
            qd.append(v)
            q_next.append(q + v * dt)
        self._qd = qd
        for joint, (q, lo, hi) in enumerate(zip(q_next, self._q_lower, self._q_upper, strict=True)):
            if q < lo or q > hi:
                self._protective_stop(f"joint {joint + 1} position limit")
                return
        self._q = q_next

    def state(self) -> ControllerState:
        return ControllerState(self.q.copy(), self.qd.copy(), self.qd_target.copy(), self.time_s,
                               self.protective_stop, self.speed_scaling)
