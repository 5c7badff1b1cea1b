"""The experiments' plots as PNG (matplotlib, headless): experiment 1's coil paths around the
mockup in 3D with its safety hemisphere (the paper's Figure 8a–b), joint 2's commanded against
its measured velocity (Figure 8c), and the tip angles commanded against achieved."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot: no display, ever

import matplotlib.pyplot as plt
import numpy as np

_BOX_EDGES = [(0, 1), (0, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 7), (6, 7), (0, 4), (1, 5), (2, 6), (3, 7)]


def _box(ax, vertices: list | None) -> None:
    if not vertices:
        return
    v = np.asarray(vertices)
    for a, b in _BOX_EDGES:
        ax.plot(*zip(v[a], v[b], strict=True), color="0.35", lw=0.8)


def _hemisphere(ax, sphere: dict | None) -> None:
    if not sphere:
        return
    c, r = np.asarray(sphere["center_mm"]), float(sphere["radius_mm"])
    u, w = np.meshgrid(np.linspace(0, 2 * np.pi, 25), np.linspace(0, np.pi / 2, 8))
    ax.plot_wireframe(c[0] + r * np.cos(u) * np.sin(w), c[1] + r * np.sin(u) * np.sin(w), c[2] + r * np.cos(w),
                      color="tab:green", lw=0.3, alpha=0.5)


def trajectories_3d(path: Path, paths: dict[int, np.ndarray], coils: dict[int, np.ndarray],
                    box_vertices: list | None, sphere: dict | None, tips: dict[int, np.ndarray] | None = None
                    ) -> Path:
    """One panel per trajectory: the coil's path (its TCP by the encoders) from home through the
    branches' poses, the poses themselves and the bent tips they face, the mockup's box and its
    safety hemisphere; axes to scale."""
    panels = sorted(paths)
    fig = plt.figure(figsize=(5.2 * max(1, len(panels)), 5.0))
    for i, traj in enumerate(panels):
        ax = fig.add_subplot(1, max(1, len(panels)), i + 1, projection="3d")
        p = paths[traj]
        if len(p):
            ax.plot(p[:, 0], p[:, 1], p[:, 2], color="tab:blue", lw=1.0, label="coil TCP (encoders)")
        c = coils.get(traj)
        if c is not None and len(c):
            ax.scatter(c[:, 0], c[:, 1], c[:, 2], color="tab:orange", s=18, label="coil poses (planned)")
        t = None if tips is None else tips.get(traj)
        if t is not None and len(t) == len(c):
            ax.scatter(t[:, 0], t[:, 1], t[:, 2], color="tab:red", s=8, label="tip (planned)")
            for a, b in zip(c, t, strict=True):
                ax.plot(*zip(a, b, strict=True), color="tab:red", lw=0.6)
        _box(ax, box_vertices)
        _hemisphere(ax, sphere)
        ax.set_box_aspect(np.ptp(np.array(ax.get_w_lims()).reshape(3, 2), axis=1))
        ax.set_title(f"trajectory {traj}")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        if i == 0:
            ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def joint_velocity(path: Path, t: np.ndarray, commanded: np.ndarray, measured: np.ndarray, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(8.0, 3.2))
    ax.plot(t, commanded, color="tab:blue", lw=1.0, label="commanded (QP)")
    ax.plot(t, measured, color="tab:orange", lw=1.0, label="measured")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("joint 2 velocity (rad/s)")
    ax.set_title(title)
    return _save(fig, ax, path)


def tip_angles(path: Path, commanded: list[float], achieved: list[float | None], predicted: list[float | None],
               labels: list[str]) -> Path:
    fig, ax = plt.subplots(figsize=(8.0, 3.6))
    x = np.arange(len(commanded))
    ax.plot(x, commanded, "s", color="0.3", label="commanded (branch)")
    ax.plot(x, [np.nan if a is None else a for a in achieved], "o", color="tab:blue", label="achieved (truth)")
    ax.plot(x, [np.nan if a is None else a for a in predicted], "x", color="tab:orange", label="predicted (daemon)")
    ax.set_xticks(x, labels, rotation=90, fontsize=6)
    ax.set_ylabel("tip angle (°)")
    return _save(fig, ax, path)


def _save(fig, ax, path: Path) -> Path:
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
