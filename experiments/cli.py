"""``armm-experiment 1|2``: the paper's experiments against a running daemon.

    armm-experiment 1 [--url http://127.0.0.1:8000] [--token T] [--out DIR] [--quick]
    armm-experiment 2 [--url http://127.0.0.1:8000] [--token T] [--out DIR] [--quick] [--no-hand]

1: magnetic actuation in the arterial mockup (experiments/magnetic.py); 2: collaborative control
with a clinician (experiments/collaborative.py). Each refuses to start, saying why and moving
nothing, when the daemon is not ready, lacks a device it needs (the scanner; the coil drive and
the CID), a needed body is not tracked, or another client holds the control lease. Ctrl-C, an
estop, or a refusal mid-run stops it: every arm to standby, the coil current to 0, and the
partial report written, marked incomplete. Exit status 0 complete, 1 incomplete, 2 refused.

The token: ``--token``, else ``$ARMM_TOKEN``; else, for a daemon on this machine, a token of
the experiment's own (engineer: the simulated room's setup needs one) made once in the daemon's
state directory (``--state-dir``, default ``~/.local/state/armm``) and kept beside its tokens.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import signal
import sys
import threading
import time
from dataclasses import asdict, replace
from pathlib import Path

import httpx

from .client import ApiRefused, Daemon
from .collaborative import PHANTOM, CollaborativeExperiment, Protocol
from .magnetic import MOCKUP, MagneticExperiment, MagneticProtocol
from .report import write_collaborative, write_magnetic

TOKEN_NAME = "armm-experiment"


class Stopped(Exception):
    pass


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="armm-experiment", description="The paper's experiments, against a daemon.")
    parser.add_argument("number", type=int, choices=(1, 2), help="1: the arterial mockup; 2: collaborative control")
    parser.add_argument("--url", default="http://127.0.0.1:8000")
    parser.add_argument("--token", default=None)
    parser.add_argument("--state-dir", type=Path, default=Path("~/.local/state/armm"))
    parser.add_argument("--out", type=Path, default=None, help="the report's folder (default: ./experiment-N-<time>)")
    parser.add_argument("--quick", action="store_true", help="a shortened run (1: trajectory 2, two branches, one "
                                                             "trial; 2: one target, the hand during it)")
    parser.add_argument("--no-hand", action="store_true", help="no simulated hand (a person brings theirs)")
    return parser


def local_token(state_dir: Path) -> str:
    """The experiment's own engineer token in the daemon's state directory (made once)."""
    from armm_server.access.roles import Role
    from armm_server.access.tokens import TokenStore, write_private

    state_dir = state_dir.expanduser()
    file = state_dir / "experiment-token"
    store = TokenStore(state_dir / "tokens.json")
    if file.exists():
        token = file.read_text().strip()
        if store.verify(token) is not None:
            return token
    if any(t["name"] == TOKEN_NAME for t in store.list()):
        store.revoke(TOKEN_NAME)
    token = store.create(TOKEN_NAME, Role.engineer)
    write_private(file, token + "\n")
    return token


class Progress:
    def __init__(self) -> None:
        self.started = time.monotonic()

    def __call__(self, done: int, total: int, what: str) -> None:
        width = 30
        filled = round(width * done / max(total, 1))
        sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} {what:<24} "
                         f"{time.monotonic() - self.started:5.0f} s")
        sys.stderr.flush()
        if done == total:
            sys.stderr.write("\n")


def refusal(daemon: Daemon, wait_ready_s: float = 15.0, number: int = 2) -> tuple[str | None, bool]:
    """Why experiment ``number`` cannot start (None: it can), and whether the daemon is simulated.
    A daemon still starting is given ``wait_ready_s`` to become ready."""
    deadline = time.monotonic() + wait_ready_s
    ready, body = daemon.ready()
    while not ready and time.monotonic() < deadline:
        time.sleep(0.25)
        ready, body = daemon.ready()
    if not ready:
        down = [f"{name} {link.get('state')}" for name, link in (body.get("links") or {}).items()
                if link.get("state") != "connected" or link.get("stream_silent")]
        return f"the daemon is not ready ({', '.join(down) or body})", False
    if number == 2:
        try:
            daemon.get("/api/v1/ultrasound")
        except ApiRefused as error:
            return f"no ultrasound scanner: {error.detail}", False
    else:
        catheter = daemon.get("/api/v1/catheter")
        if catheter.get("fault"):
            return f"the coil drive or the CID is faulted: {catheter['fault']}", False
    try:
        daemon.get("/api/v1/sim/bodies")
        simulated = True
    except ApiRefused as error:
        if error.status != 404:
            raise
        simulated = False
    if number == 1 and simulated:
        try:
            daemon.get("/api/v1/sim/catheter")
        except ApiRefused as error:
            return f"no simulated catheter in a mockup: {error.detail}", simulated
    bodies = {b["name"]: b for b in daemon.get("/api/v1/world")["bodies"]}
    needed = ["UR10"] + ([] if simulated else [PHANTOM if number == 2 else MOCKUP])
    missing = [n for n in needed if n not in bodies or not bodies[n]["valid"]]
    if missing:
        return f"not tracked: {', '.join(missing)}", simulated
    try:
        daemon.post("/api/v1/control")
    except ApiRefused as error:
        return f"the control lease: {error.detail}", simulated
    return None, simulated


class Presence:
    """Ctrl-C caught (in the main thread) and the lease's presence posted as a console does."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.stop: dict[str, str] = {}
        self.in_main = threading.current_thread() is threading.main_thread()  # a test runs it on a thread
        self.previous = signal.signal(signal.SIGINT, self._interrupted) if self.in_main else None
        self.last = time.monotonic()

    def _interrupted(self, signum, frame) -> None:
        self.stop["why"] = "interrupted (Ctrl-C)"

    def __call__(self) -> None:
        if "why" in self.stop:
            raise Stopped(self.stop["why"])
        if time.monotonic() - self.last > 2.0:
            self.daemon.post("/api/v1/control")
            self.last = time.monotonic()

    def close(self) -> None:
        if self.in_main:
            signal.signal(signal.SIGINT, self.previous)


def _carry_out(daemon: Daemon, experiment, presence: Presence) -> tuple[bool, str | None, float, str]:
    """Set up and run; on anything that stops it, every arm to standby and the coil to 0 A."""
    started, wall = time.monotonic(), datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    complete, why = False, None
    try:
        experiment.set_up()
        experiment.run()
        complete = True
    except (Stopped, ApiRefused, RuntimeError, TimeoutError, httpx.TransportError) as error:
        why = str(error)
        sys.stderr.write(f"\narmm-experiment: stopped: {why}\n")
        for arm in ("ur10", "ur5"):
            with contextlib.suppress(ApiRefused, httpx.TransportError):
                daemon.post(f"/api/v1/arms/{arm}/standby")
        with contextlib.suppress(ApiRefused, httpx.TransportError):
            daemon.post("/api/v1/catheter/release")
    finally:
        presence.close()
        tear_down = getattr(experiment, "tear_down", None)
        if tear_down is not None:
            tear_down()
        with contextlib.suppress(ApiRefused, httpx.TransportError):
            daemon.delete("/api/v1/control")
    return complete, why, time.monotonic() - started, wall


def run_collaborative(args: argparse.Namespace, daemon: Daemon, simulated: bool, out: Path) -> int:
    protocol = Protocol()
    if args.quick:
        protocol = replace(protocol, targets_x_mm=(0.0,), hand_target=0)
    if args.no_hand:
        protocol = replace(protocol, hand_target=None)
    presence = Presence(daemon)
    experiment = CollaborativeExperiment(daemon, protocol, out, simulated, Progress(), presence)
    complete, why, seconds, wall = _carry_out(daemon, experiment, presence)
    run = {"started_at": wall, "seconds": seconds, "url": args.url, "simulated": simulated,
           "complete": complete, "stopped_because": why, "quick": args.quick, "protocol": asdict(protocol)}
    report = write_collaborative(out, run, experiment.results, experiment.episodes, experiment.summary())
    print(f"armm-experiment 2: {'complete' if complete else 'INCOMPLETE'}; report {report}")
    return 0 if complete else 1


def run_magnetic(args: argparse.Namespace, daemon: Daemon, simulated: bool, out: Path, token: str) -> int:
    protocol = MagneticProtocol()
    if args.quick:
        protocol = replace(protocol, trajectories=(2,), trials=1, branches=(0, 3))
    presence = Presence(daemon)
    experiment = MagneticExperiment(daemon, protocol, out, simulated, Progress(), presence, args.url, token)
    complete, why, seconds, wall = _carry_out(daemon, experiment, presence)
    run = {"started_at": wall, "seconds": seconds, "url": args.url, "simulated": simulated,
           "complete": complete, "stopped_because": why, "quick": args.quick, "protocol": asdict(protocol)}
    rows = [] if experiment.log is None else experiment.log.rows
    report = write_magnetic(out, run, experiment.results, experiment.summary(), rows, experiment.box_vertices,
                            experiment.sphere)
    print(f"armm-experiment 1: {'complete' if complete else 'INCOMPLETE'}; report {report}")
    return 0 if complete else 1


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    token = args.token or os.environ.get("ARMM_TOKEN") or local_token(args.state_dir)
    daemon = Daemon(args.url, token)
    try:
        try:
            why, simulated = refusal(daemon, number=args.number)
        except (ApiRefused, OSError, httpx.TransportError) as error:  # refused, or no daemon there
            print(f"armm-experiment: cannot start: {error} ({args.url})", file=sys.stderr)
            return 2
        if why is not None:
            print(f"armm-experiment: cannot start: {why}; nothing was moved", file=sys.stderr)
            return 2
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = args.out or Path(f"experiment-{args.number}-{stamp}")
        out.mkdir(parents=True, exist_ok=True)
        if args.number == 1:
            return run_magnetic(args, daemon, simulated, out, token)
        return run_collaborative(args, daemon, simulated, out)
    finally:
        daemon.close()


if __name__ == "__main__":
    sys.exit(main())
