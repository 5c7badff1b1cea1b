"""The shared memory of the arms, and its one owner.

Every arm's runtime reads the world the daemon writes per tracker frame and the other arm's parts,
writes its own parts after each command, and appends its cycles to a ring a recording drains
(arms/shm.py, arms/cycles.py). The daemon creates every block, hands each runtime their names
(:class:`ArmBlocks`; an arm process opens them by name), and unlinks them all when it stops
(:meth:`RoomBlocks.close`): the blocks outlive a restarted arm process, and nothing is left for
Python's resource tracker to clean up.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..arm import build_collision_model
from ..config import ArmmConfig
from .cycles import CycleRing
from .shm import ArmGeometryWriter, WorldWriter


@dataclass(frozen=True)
class ArmBlocks:
    """The names of the blocks one arm's runtime opens."""

    world: str
    own: str  # this arm's parts, written after each of its commands
    others: dict[str, str]  # another arm → its parts' block
    cycles: str  # this arm's cycles, for a recording


class RoomBlocks:
    """The world block, each arm's parts block and each arm's cycle ring, created here and
    unlinked by :meth:`close` (idempotent)."""

    def __init__(self, config: ArmmConfig) -> None:
        self.world = WorldWriter()
        self.geometry = {name: ArmGeometryWriter(len(build_collision_model(c).parts))
                         for name, c in config.arms.items()}
        self.cycles = {name: CycleRing() for name in config.arms}
        self.closed = False

    def for_arm(self, name: str) -> ArmBlocks:
        return ArmBlocks(self.world.name, self.geometry[name].name,
                         {other: block.name for other, block in self.geometry.items() if other != name},
                         self.cycles[name].name)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for block in self.geometry.values():
            block.close()
        self.world.close()
        for ring in self.cycles.values():
            ring.close()
