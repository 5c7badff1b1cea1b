"""What the daemon and an arm's runtime say to each other, as types: the commands the state
machine may refuse (each a request answered by a reply), the orders obeyed without an answer
(estop, fault, stop), the arm's status, its events and the arm process's life (ready, failed,
stopped).

The same messages cross a pipe to an arm process (pickled) and are handed over in memory to an
arm on the daemon's loop (:mod:`armm_server.arms.handle`): one vocabulary, whichever hosts the
arm. The status is what the daemon reads of an arm (its state, its target's number, who holds
it); the telemetry view in it (``view``, millimetres, rounded) is for display only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

# ---- commands: answered by a Reply ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SetTarget:
    """A validated, reachable target (metres and a rotation matrix in {G}); answered with its number."""

    p_g: np.ndarray
    R_g: np.ndarray
    max_speed: float | None
    requester: str


@dataclass(frozen=True, slots=True)
class CheckTarget:
    """May ``requester`` give the arm a target now? (Refused: the state or the holder says why.)"""

    requester: str


@dataclass(frozen=True, slots=True)
class Standby:
    reason: str


@dataclass(frozen=True, slots=True)
class Resume:
    requester: str


@dataclass(frozen=True, slots=True)
class ResetEstop:
    pass


@dataclass(frozen=True, slots=True)
class Acquire:
    """``owner`` (a service) alone moves the arm until it releases it."""

    owner: str
    purpose: str


@dataclass(frozen=True, slots=True)
class Release:
    owner: str


@dataclass(frozen=True, slots=True)
class Diagnose:
    """The loop's statistics, latencies and link (answered with a dict)."""


@dataclass(frozen=True, slots=True)
class ResetDiagnostics:
    pass


Command = SetTarget | CheckTarget | Standby | Resume | ResetEstop | Acquire | Release | Diagnose | ResetDiagnostics

# ---- orders: obeyed at once, no answer -------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Estop:
    """Stop now, whoever holds the arm; ``requested_ns``: when it was asked (monotonic)."""

    reason: str
    requested_ns: int


@dataclass(frozen=True, slots=True)
class Fault:
    reason: str


@dataclass(frozen=True, slots=True)
class Stop:
    """Shutdown: stand by, wait until still, close the driver (an arm process then exits)."""

    reason: str


Order = Estop | Fault | Stop

# ---- from the arm ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ArmStatus:
    """What the daemon knows of an arm: sent at the telemetry rate, at every transition and with
    every reply."""

    state: str
    reason: str
    target_seq: int  # counts accepted targets: a service knows whether the target is still its own
    owner: str | None
    owner_purpose: str
    target: dict | None  # the target as the client gave it (mm, rad)
    q: tuple[float, ...] | None  # the latest robot state (None: none yet)
    qd: tuple[float, ...] | None
    sample_ns: int
    hand_distance_m: float
    separation: dict  # the hand's protective separation distance, term by term
    stream_silent: bool
    link: dict
    realtime: dict | None  # an arm process's scheduling (None: the arm runs on the daemon's loop)
    pid: int
    view: dict  # the telemetry view (mm, rounded): for display, never read back


@dataclass(frozen=True, slots=True)
class Request:
    id: int
    command: Command


@dataclass(frozen=True, slots=True)
class Refusal:
    """Why a command was not carried out: the state machine refused it (HTTP 409), or it failed."""

    kind: Literal["refused", "error"]
    message: str
    state: str | None = None
    holder: str | None = None


@dataclass(frozen=True, slots=True)
class Reply:
    id: int
    result: Any
    refusal: Refusal | None
    status: ArmStatus  # after the command: newer than any status sent before it


@dataclass(frozen=True, slots=True)
class StatusUpdate:
    status: ArmStatus


@dataclass(frozen=True, slots=True)
class Event:
    """An event of the arm's, numbered and logged by the daemon's EventLog like its own."""

    source: str
    kind: str
    message: str
    level: int
    data: dict


@dataclass(frozen=True, slots=True)
class Ready:
    """The arm process's driver is connected and its loop about to start."""

    status: ArmStatus


@dataclass(frozen=True, slots=True)
class Failed:
    error: str


@dataclass(frozen=True, slots=True)
class Stopped:
    outcome: str
    status: ArmStatus
