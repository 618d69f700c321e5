"""A matplotlib 3-D picture of the cell's markers (core.scene): what RViz shows, where no RViz runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.kinematics import frames
from ..core.scene import Scene


def scene_figure(scene: Scene, model, q: np.ndarray, delta: np.ndarray | None, path: str | Path,
                 title: str = "") -> Path:
    """Draw ``scene`` (and the arm at readings ``q`` as a stick figure through its DH frames) into a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(9, 7), dpi=110)
    ax = fig.add_subplot(projection="3d")
    arm = frames(model, q, delta)[:, :3, 3]
    ax.plot(*arm.T, "-o", color="0.45", lw=4, ms=4, label="arm (DH frame origins)")
    for seg in scene.joint_set_beams:
        ax.plot(*seg.T, color="orange", lw=0.6, alpha=0.6)
    if len(scene.joint_set_beams):
        ax.plot([], [], color="orange", lw=0.6, label="recorded joint sets' beams")
    for label, seg in scene.lines.items():
        ax.plot(*seg.T, color="tab:blue", lw=1.6)
        for sq in scene.squares.get(label, ()):
            ax.plot(*sq.T, color="0.2", lw=1.0)
        ax.text(*scene.squares[label][0, 0], f" {label}", fontsize=8)
    ax.plot([], [], color="tab:blue", label="fitted lines (per placement)")
    for stations in scene.residual_arrows:
        for a in stations:
            ax.plot(*a.T, color="magenta", lw=1.0)
    if len(scene.residual_arrows):
        ax.plot([], [], color="magenta", label=f"residuals x{scene.residual_scale:g}")
    for seg, color, name in ((scene.beam_now, "red", "beam now, nominal"),
                             (scene.beam_now_calibrated, "green", "beam now, calibrated")):
        if seg is not None:
            ax.plot(*seg.T, color=color, lw=2.0, label=name)
    if len(scene.spots):
        ax.scatter(*scene.spots.T, color="red", s=12, label="PSD spots")
    pts = np.vstack([arm, scene.joint_set_beams.reshape(-1, 3), *scene.lines.values()])
    c, r = (pts.max(0) + pts.min(0)) / 2, (pts.max(0) - pts.min(0)).max() / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(max(c[2] - r, 0), c[2] + r)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.view_init(elev=22, azim=-60)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
