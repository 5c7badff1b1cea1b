"""An arm as the console and the API show it: millimetres, degrees, rounded, with names for the
step's rows. Built from the :class:`~armm_server.arm.Arm` by the runtime that hosts it, at the
telemetry rate and with every reply; the daemon reads nothing back out of it (the typed
:class:`~armm_server.arms.messages.ArmStatus` carries what it acts on).
"""

from __future__ import annotations

import math

import numpy as np

from planner.distance import ArmCollisionModel
from planner.se3 import matrix_to_rotvec

from ..arm import Arm

_STILL = np.zeros(6)

#: the keys of :meth:`ArmView.telemetry` that the arm's summary (:meth:`ArmView.summary`) leaves out
TELEMETRY_ONLY = ("links_mm", "parts", "base_mm", "closest_pair", "clearances_mm", "hand", "planner", "loop")


def rounded(values: np.ndarray | list[float], digits: int, scale: float = 1.0) -> list[float]:
    """``values`` × ``scale`` rounded, as a list (the views' numbers: float arithmetic on a few
    values costs a fraction of a numpy call)."""
    seq = values.tolist() if isinstance(values, np.ndarray) else values
    return [round(v * scale, digits) for v in seq]


class PartsView:
    """The arm's parts as the console draws them, from a step's placements (parts × 12, each
    rotation row-major then centre), in mm: each capsule's axis ends and radius, the tool's kind,
    size and pose. What never changes is worked out once; a view rounds all parts' numbers in a
    few array operations (it is built at the telemetry rate)."""

    def __init__(self, collision: ArmCollisionModel) -> None:
        self.static: list[dict] = []
        self.capsules: list[int] = []
        self.tools: list[int] = []
        half = []
        for i, part in enumerate(collision.parts):
            if part.radius > 0.0:
                self.capsules.append(i)
                half.append(part.half_length)
                self.static.append({"name": part.name, "kind": "capsule", "radius_mm": round(part.radius * 1e3, 1)})
                continue
            self.tools.append(i)
            geometry = part.geometry
            if hasattr(geometry, "halfSide"):
                kind, size = "box", 2e3 * np.asarray(geometry.halfSide)
            else:
                kind, size = "cylinder", np.array([geometry.radius * 1e3, geometry.halfLength * 2e3])
            self.static.append({"name": part.name, "kind": kind, "size_mm": size.round(1).tolist()})
        self._half = np.array(half)[:, None]

    def __call__(self, placements: np.ndarray) -> list[dict]:
        out = [dict(s) for s in self.static]
        capsules = placements[self.capsules]
        centre = capsules[:, 9:12]
        axis = capsules[:, [2, 5, 8]] * self._half  # each capsule's local z (its rotation's third column)
        ends_mm = (np.concatenate([centre - axis, centre + axis], axis=1) * 1e3).round(1).tolist()
        for i, ends in zip(self.capsules, ends_mm, strict=True):
            out[i]["a_mm"], out[i]["b_mm"] = ends[:3], ends[3:]
        tools = placements[self.tools]
        centres_mm = (tools[:, 9:12] * 1e3).round(1).tolist()
        rotations = tools[:, :9].round(5).reshape(-1, 3, 3).tolist()
        for i, centre_mm, rotation in zip(self.tools, centres_mm, rotations, strict=True):
            out[i]["center_mm"], out[i]["rotation"] = centre_mm, rotation
        return out


class ArmView:
    """The views of one arm (what never changes about its parts is worked out once)."""

    def __init__(self, arm: Arm) -> None:
        self.arm = arm
        self.parts_view = PartsView(arm.collision)

    def summary(self) -> dict:
        """The arm's state, pose, target and link (GET /api/v1/arms/{name})."""
        arm = self.arm
        out = arm.out
        pose = out.tcp
        q = arm.sample.q if arm.sample is not None else arm.input.q
        qd = arm.sample.qd if arm.sample is not None else _STILL
        return {
            "name": arm.name,
            "model": arm.config.model,
            "tool": arm.config.tool.kind,
            "state": str(arm.state),
            "reason": arm.reason,
            "q_rad": rounded(q, 6),
            "qd_rad_s": rounded(qd, 6),
            "sample_ns": None if arm.sample is None else int(arm.sample.arrival_ns),
            "tcp": {"position_mm": rounded(pose[:3, 3], 3, 1e3),
                    "rotvec_rad": rounded(matrix_to_rotvec(pose[:3, :3]), 6)},
            "target": None if arm.target_request is None else arm.target_request.as_dict(),
            "target_seq": arm.target_seq,
            "owner": None if arm.owner is None else {"holder": arm.owner, "purpose": arm.owner_purpose},
            "min_distance_mm": None if not out.pair_count else round(out.min_distance * 1e3, 2),
            "control_rate_hz": arm.config.control_rate_hz,
            "link": arm.driver.link.as_dict(),
            "stream_silent": arm.stream_silent,
            # the controller executes commands (a UR: its control program runs), as the last state said
            "program_running": arm.sample is not None and bool(arm.sample.controllable),
        }

    def telemetry(self) -> dict:
        """The summary, with the parts, the pairs, the planner's terms and the loop's pacing."""
        arm = self.arm
        out = self.summary()
        last = arm.out
        step = arm.last_result
        out["links_mm"] = [rounded(point, 2, 1e3) for point in last.joints]
        out["parts"] = self.parts_view(last.parts)
        out["base_mm"] = list(arm.config.base.position_mm)
        clearances: dict[str, float] = {}  # per obstacle within the pairs' range: its nearest part
        for _, other, d in arm.pair_names(last):
            if d < clearances.get(other, math.inf):
                clearances[other] = d
        out["clearances_mm"] = {k: round(v * 1e3, 2) for k, v in clearances.items()}
        closest = None
        if last.closest >= 0:
            values = last.pair_values[last.closest].tolist()
            closest = {"part": arm.collision.parts[int(last.pair_part[last.closest])].name,
                       "other": arm.surroundings.name_of(int(last.pair_obstacle[last.closest])),
                       "distance_mm": round(values[0] * 1e3, 2),
                       "p_r_mm": rounded(values[1:4], 2, 1e3), "p_n_mm": rounded(values[4:7], 2, 1e3)}
        out["closest_pair"] = closest
        hand_mm = None if not math.isfinite(arm.hand_distance) else round(arm.hand_distance * 1e3, 1)
        clearance = arm.min_clearance_m
        out["min_clearance_mm"] = None if not math.isfinite(clearance) else round(clearance * 1e3, 2)
        out["hand"] = {"distance_mm": hand_mm, "trigger_mm": round(arm.separation.total_m * 1e3, 1)}
        out["planner"] = None if step is None else {
            "v_a_mm_s": rounded(step.v_a, 3, 1e3),
            "v_r_mm_s": rounded(step.v_r, 3, 1e3),
            "v_e_mm_s": rounded(step.v_e, 3, 1e3),
            "omega_rad_s": rounded(step.omega, 5),
            "qd_cmd_rad_s": rounded(step.qd, 5),
            "position_error_mm": round(step.position_error * 1e3, 3),
            "angle_error_deg": round(math.degrees(step.angle_error), 4),
            "turn": arm.turn_sides(),
            "rows": step.rows,
            "active_rows": step.active_rows,
            "qp_status": step.qp_status,
            "qp_ok": step.qp_ok,
            "qp_iterations": step.qp_iterations,
            "step_us": round(arm.stats.last_step_ns / 1e3, 1),
            "backend": arm.stepper.backend,
            "qp_failures": arm.qp_failures,
        }
        out["loop"] = {"cycles": arm.stats.cycles, "skipped_samples": arm.driver.link.skipped,
                       "late_periods": arm.stats.late,
                       "last_step_us": round(arm.stats.last_step_ns / 1e3, 1),
                       "max_step_us": round(arm.stats.max_step_ns / 1e3, 1),
                       "last_period_ms": round(arm.stats.last_period_ns / 1e6, 3)}
        return out

