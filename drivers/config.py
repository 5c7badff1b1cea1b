"""Configuration models of each driver kind; the daemon's config unions them by ``kind``.

They live beside the drivers (not in the daemon) so that the simulators, which may not import the
daemon, can read their own settings.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class MockDriverConfig(_Strict):
    """An inert test double: the test sets what it reads and asserts what it was sent."""

    kind: Literal["mock"]


class SimArmDriverConfig(_Strict):
    """The arm of the embedded simulation (the kinematic UR controller model, in process)."""

    kind: Literal["sim"]
    watchdog_s: PositiveFloat = Field(0.1, description="stop when no command came for this long")
    clock: Literal["loop", "thread"] = Field(
        "loop",
        description="tick the controller model on the event loop (every state is answered in time; the "
        "loop's 1 ms timer granularity jitters the period) or in a thread of its own (an exact period, "
        "but the thread competes with the daemon for the GIL and states get skipped)",
    )


class SimTrackerDriverConfig(_Strict):
    """The simple embedded tracker: ground truth plus Gaussian noise."""

    kind: Literal["sim"]
    rate_hz: PositiveFloat = 120.0
    noise_mm: NonNegativeFloat = Field(0.1, description="σ of the position noise per axis")
    noise_deg: NonNegativeFloat = Field(0.05, description="σ of the orientation noise")
    seed: int = 0


class SimAmplifierDriverConfig(_Strict):
    """The embedded coil amplifier: an R-L coil under a rate-limited current loop."""

    kind: Literal["sim"]
    resistance_ohm: PositiveFloat = 3.4
    inductance_h: PositiveFloat = 0.15
    slew_a_s: PositiveFloat = Field(10.0, description="ramp rate of the current setpoint")


class SimCIDDriverConfig(_Strict):
    """The embedded catheter insertion device: a servo that integrates its commanded speed."""

    kind: Literal["sim"]
    max_speed_mm_s: PositiveFloat = 20.0
