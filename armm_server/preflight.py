"""What is checked before the daemon starts anything: the compiled step loads (when configured),
its state files can be read, and the addresses it (and its simulators) will serve are free. Each
problem is one sentence naming the file or the address and what holds it, rather than a
traceback from deep in a start-up.

Finding the holder of a port reads /proc (the inode of the listening socket, then which process
has it open); on another system, or for another user's process, only the address is named.
"""

from __future__ import annotations

import contextlib
import os
import socket
from pathlib import Path

from .access.audit import AuditLog
from .access.tokens import TokenStore
from .config import ArmmConfig


def compiled_step_missing(config: ArmmConfig) -> str | None:
    """Why the configured compiled step cannot load, in one line naming how to build it (None: it loads)."""
    if config.planner.backend != "compiled":
        return None
    from planner.cycle import compiled_available

    why = compiled_available()
    if why is None:
        return None
    return (f"planner.backend is compiled but the compiled step (planner._cycle) does not load ({why}): build it "
            "with ./scripts/run or pip install . (a C++ compiler is needed), or set planner.backend: python")


def check_state(state_dir: Path) -> None:
    """Raise StateFileError naming the first state file that cannot be used (nothing is rewritten)."""
    TokenStore(state_dir / "tokens.json")
    AuditLog(state_dir / "audit.db").close()


def _listening_inode(host: str, port: int, udp: bool) -> int | None:
    want = f"{port:04X}"
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/net/{'udp' if udp else 'tcp'}").read_text().splitlines()[1:]:
            fields = line.split()
            address, state, inode = fields[1], fields[3], int(fields[9])
            if address.endswith(":" + want) and (udp or state == "0A"):  # 0A: LISTEN
                return inode
    return None


def holder(host: str, port: int, udp: bool = False) -> str | None:
    """'pid N (command)' of the process holding the port, when /proc tells."""
    inode = _listening_inode(host, port, udp)
    if not inode:
        return None
    target = f"socket:[{inode}]"
    for pid in filter(str.isdigit, os.listdir("/proc")):
        with contextlib.suppress(OSError):
            for fd in os.listdir(f"/proc/{pid}/fd"):
                if os.readlink(f"/proc/{pid}/fd/{fd}") == target:
                    command = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
                    return f"pid {pid} ({command[:80]})"
    return None


def _free(host: str, port: int, udp: bool = False) -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM if udp else socket.SOCK_STREAM) as s:
        if not udp:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn and asyncio's servers bind
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def addresses(config: ArmmConfig, host: str, port: int) -> list[tuple[str, str, int, bool]]:
    """(what, host, port, udp) for the API and every simulated device the daemon will serve."""
    out = [("the API", host, port, False)]
    for name in config.simulation.ur_arms:
        driver = config.arms[name].driver
        for what, p in (("RTDE", driver.rtde_port), ("secondary interface", driver.secondary_port),  # type: ignore[union-attr]
                        ("dashboard server", driver.dashboard_port)):  # type: ignore[union-attr]
            out.append((f"the simulated {name}'s {what}", driver.host, p, False))  # type: ignore[union-attr]
    if config.simulation.ultrasound is not None:
        driver = config.ultrasound.driver
        out.append(("the simulated ultrasound scanner", driver.host, driver.port, False))  # type: ignore[union-attr]
    if config.foxglove.enabled and config.foxglove.port:
        out.append(("Foxglove live", config.foxglove.host, config.foxglove.port, False))
    if config.simulation.tracker is not None:
        driver = config.tracking.driver
        out.append(("the simulated tracker's command port", driver.server, driver.command_port, True))  # type: ignore[union-attr]
    return out


def taken(config: ArmmConfig, host: str, port: int) -> str | None:
    """A sentence naming the first address already taken and by what, or None."""
    for what, h, p, udp in addresses(config, host, port):
        if not _free(h, p, udp):
            by = holder(h, p, udp)
            return (f"{h}:{p} ({what}{', UDP' if udp else ''}) is already in use"
                    + (f" by {by}" if by else "") + ": is another armm-server running? (--port, or stop it)")
    return None
