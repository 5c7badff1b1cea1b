"""The three roles, each including the one before (viewer < operator < engineer)."""

from __future__ import annotations

import enum


class Role(enum.IntEnum):
    viewer = 1  # read state and telemetry; estop
    operator = 2  # targets, standby/resume, catheter, objects, estop reset, the control lease
    engineer = 3  # registration, simulated bodies, CID reboot and coil reset, the audit log

    def __str__(self) -> str:
        return self.name

    @classmethod
    def parse(cls, text: str) -> Role:
        try:
            return cls[text]
        except KeyError:
            raise ValueError(f"unknown role {text!r}; roles: {', '.join(r.name for r in cls)}") from None
