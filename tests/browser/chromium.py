"""Debian's Chromium for the browser tests and bench/console.py: how it is launched, and kept
below the daemon it is pointed at."""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--disable-dev-shm-usage", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def chromium_below_the_daemon(niceness: int = 10) -> None:
    """Chromium's threads started by this process at ``niceness``. Run as root, its GPU process raises
    itself to nice -8, and drawing WebGL in software (SwiftShader) there would take the CPU from
    the daemon under test and from the simulated devices, which a console on another machine
    never does."""
    mine = {os.getpid()}
    for entry in sorted(Path("/proc").glob("[0-9]*"), key=lambda e: int(e.name)):
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid in mine:
                mine.add(int(entry.name))
        except (OSError, ValueError, IndexError):
            continue
    for pid in mine - {os.getpid()}:
        with contextlib.suppress(OSError):
            if not (Path(f"/proc/{pid}/comm").read_text().startswith("chrom")):
                continue
            for task in Path(f"/proc/{pid}/task").iterdir():
                with contextlib.suppress(OSError):
                    os.setpriority(os.PRIO_PROCESS, int(task.name), niceness)
