"""A camera rig file: the optical tracker's cameras, where they stand and what they see.

One format read at two ends: the simulated tracker builds its cameras from it, and the daemon
sends the same cameras to the console, which draws their fields of view. A file is YAML with a
``cameras`` list (each a ``name``, a ``position_m`` and an aim point ``target_m`` in {G}, metres,
z up) and optional ``defaults`` for the keys every camera shares (``fov_h_deg``, ``fov_v_deg``,
``width``, ``height``, ``max_range_m``). For a real room, the positions come from the tracker's
calibration (Motive exports each camera's pose) taken into {G} with the workspace registration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

DEFAULT_RIG = Path(__file__).resolve().parent / "rigs" / "armm-flex13x8.yaml"


@dataclass(frozen=True)
class RigCamera:
    name: str
    position_m: tuple[float, float, float]
    target_m: tuple[float, float, float]
    fov_h_deg: float = 56.0
    fov_v_deg: float = 46.0
    width: int = 1280
    height: int = 1024
    max_range_m: float = 6.0

    def rotation(self) -> np.ndarray:
        """World → camera rotation, rows: image x (right), image y (down), the optical axis; the
        world's +z up in the image (a camera looking straight down takes +x as its image x)."""
        z = np.subtract(self.target_m, self.position_m).astype(float)
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        if np.linalg.norm(x) < 1e-9:
            x = np.cross(z, [1.0, 0.0, 0.0])
        x /= np.linalg.norm(x)
        return np.vstack([x, np.cross(z, x), z])

    def as_dict(self) -> dict:
        """For the console: the camera's pose in {G} (mm; ``axes`` the rows of :meth:`rotation`)
        and its field of view."""
        return {"name": self.name, "position_mm": [round(v * 1e3, 1) for v in self.position_m],
                "axes": self.rotation().round(6).tolist(), "fov_h_deg": self.fov_h_deg, "fov_v_deg": self.fov_v_deg,
                "range_mm": round(self.max_range_m * 1e3, 1)}


def read_rig(path: str | Path | None = None) -> tuple[list[RigCamera], dict]:
    """The cameras of a rig file (:data:`DEFAULT_RIG` when ``path`` is None) and the file's keys.
    A camera without a name, a position or an aim point, one aimed at itself, or a field of view
    outside (0°, 180°) is a ValueError naming the camera."""
    data = yaml.safe_load(Path(path or DEFAULT_RIG).read_text())
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), list) or not data["cameras"]:
        raise ValueError(f"{path or DEFAULT_RIG}: a rig file needs a non-empty 'cameras' list")
    defaults = data.get("defaults") or {}
    cameras = []
    for k, spec in enumerate(data["cameras"]):
        s = {**defaults, **spec}
        try:
            camera = RigCamera(str(s["name"]), _point(s["position_m"]), _point(s["target_m"]),
                               float(s.get("fov_h_deg", 56.0)), float(s.get("fov_v_deg", 46.0)),
                               int(s.get("width", 1280)), int(s.get("height", 1024)),
                               float(s.get("max_range_m", 6.0)))
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"camera {k + 1} of the rig file: {error}") from None
        if math.dist(camera.position_m, camera.target_m) < 1e-6:
            raise ValueError(f"camera {camera.name!r}: its target is its own position")
        if not (0 < camera.fov_h_deg < 180 and 0 < camera.fov_v_deg < 180):
            raise ValueError(f"camera {camera.name!r}: a field of view must lie in (0°, 180°)")
        cameras.append(camera)
    return cameras, data


def _point(value: object) -> tuple[float, float, float]:
    p = tuple(float(v) for v in value)  # type: ignore[attr-defined]
    if len(p) != 3 or not all(math.isfinite(v) for v in p):
        raise ValueError(f"{value!r} is not a finite 3-vector")
    return p  # type: ignore[return-value]
