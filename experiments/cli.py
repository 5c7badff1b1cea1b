"""``armm-experiment 2``: the paper's second experiment against a running daemon.

    armm-experiment 2 [--url http://127.0.0.1:8000] [--token T] [--out DIR] [--quick] [--no-hand]

It refuses to start, saying why and moving nothing, when the daemon is not ready, has no
ultrasound scanner, a needed body is not tracked, or another client holds the control lease.
Ctrl-C, an estop, or a refusal mid-run stops it: every arm to standby, and the partial report
written, marked incomplete. Exit status 0 complete, 1 incomplete, 2 refused.

The token: ``--token``, else ``$ARMM_TOKEN``; else, for a daemon on this machine, a token of
the experiment's own (engineer: the simulated room's setup needs one) made once in the daemon's
state directory (``--state-dir``, default ``~/.local/state/armm``) and kept beside its tokens.
Experiment 1 (the arterial mockup) is not built yet: the command says so.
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

from .client import ApiRefused, Daemon
from .collaborative import PHANTOM, CollaborativeExperiment, Protocol
from .report import write_collaborative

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
    parser.add_argument("--quick", action="store_true", help="a shortened run: one target, the hand during it")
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


def refusal(daemon: Daemon, wait_ready_s: float = 15.0) -> tuple[str | None, bool]:
    """Why the experiment cannot start (None: it can), and whether the daemon is simulated. A
    daemon still starting is given ``wait_ready_s`` to become ready."""
    deadline = time.monotonic() + wait_ready_s
    ready, body = daemon.ready()
    while not ready and time.monotonic() < deadline:
        time.sleep(0.25)
        ready, body = daemon.ready()
    if not ready:
        down = [f"{name} {link.get('state')}" for name, link in (body.get("links") or {}).items()
                if link.get("state") != "connected" or link.get("stream_silent")]
        return f"the daemon is not ready ({', '.join(down) or body})", False
    try:
        daemon.get("/api/v1/ultrasound")
    except ApiRefused as error:
        return f"no ultrasound scanner: {error.detail}", False
    try:
        daemon.get("/api/v1/sim/bodies")
        simulated = True
    except ApiRefused as error:
        if error.status != 404:
            raise
        simulated = False
    bodies = {b["name"]: b for b in daemon.get("/api/v1/world")["bodies"]}
    needed = ["UR10"] + ([] if simulated else [PHANTOM])
    missing = [n for n in needed if n not in bodies or not bodies[n]["valid"]]
    if missing:
        return f"not tracked: {', '.join(missing)}", simulated
    try:
        daemon.post("/api/v1/control")
    except ApiRefused as error:
        return f"the control lease: {error.detail}", simulated
    return None, simulated


def run_collaborative(args: argparse.Namespace, daemon: Daemon, simulated: bool, out: Path) -> int:
    protocol = Protocol()
    if args.quick:
        protocol = replace(protocol, targets_x_mm=(0.0,), hand_target=0)
    if args.no_hand:
        protocol = replace(protocol, hand_target=None)
    stop: dict[str, str] = {}

    def interrupted(signum, frame) -> None:
        stop["why"] = "interrupted (Ctrl-C)"

    in_main = threading.current_thread() is threading.main_thread()  # a test runs it on a thread
    previous = signal.signal(signal.SIGINT, interrupted) if in_main else None
    last_presence = [time.monotonic()]

    def should_stop() -> None:
        if "why" in stop:
            raise Stopped(stop["why"])
        if time.monotonic() - last_presence[0] > 2.0:  # the lease's presence, as a console posts it
            daemon.post("/api/v1/control")
            last_presence[0] = time.monotonic()

    experiment = CollaborativeExperiment(daemon, protocol, out, simulated, Progress(), should_stop)
    started, wall = time.monotonic(), datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    complete, why = False, None
    try:
        experiment.set_up()
        experiment.run()
        complete = True
    except (Stopped, ApiRefused, RuntimeError, TimeoutError) as error:
        why = str(error)
        sys.stderr.write(f"\narmm-experiment: stopped: {why}\n")
        for arm in ("ur10", "ur5"):
            with contextlib.suppress(ApiRefused):
                daemon.post(f"/api/v1/arms/{arm}/standby")
    finally:
        if in_main:
            signal.signal(signal.SIGINT, previous)
        with contextlib.suppress(ApiRefused):
            daemon.delete("/api/v1/control")
    run = {"started_at": wall, "seconds": time.monotonic() - started, "url": args.url, "simulated": simulated,
           "complete": complete, "stopped_because": why, "quick": args.quick, "protocol": asdict(protocol)}
    report = write_collaborative(out, run, experiment.results, experiment.episodes, experiment.summary())
    print(f"armm-experiment 2: {'complete' if complete else 'INCOMPLETE'}; report {report}")
    return 0 if complete else 1


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.number == 1:
        print("armm-experiment 1 (the arterial mockup) is not built yet; experiment 2 is.", file=sys.stderr)
        return 2
    token = args.token or os.environ.get("ARMM_TOKEN") or local_token(args.state_dir)
    daemon = Daemon(args.url, token)
    try:
        try:
            why, simulated = refusal(daemon)
        except (ApiRefused, OSError) as error:
            print(f"armm-experiment: cannot start: {error}", file=sys.stderr)
            return 2
        if why is not None:
            print(f"armm-experiment: cannot start: {why}; nothing was moved", file=sys.stderr)
            return 2
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        out = args.out or Path(f"experiment-{args.number}-{stamp}")
        out.mkdir(parents=True, exist_ok=True)
        return run_collaborative(args, daemon, simulated, out)
    finally:
        daemon.close()


if __name__ == "__main__":
    sys.exit(main())
