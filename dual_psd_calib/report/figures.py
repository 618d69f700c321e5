"""The report's figures (matplotlib, Agg backend, PNG files). Each takes computed numbers, draws, saves.

No computation here beyond arranging numbers for a plot: the numbers come
from core (identification, validation).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")                     # no display: files only
import matplotlib.pyplot as plt
import numpy as np

DPI = 110


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def spread(before: dict, after: dict, path: Path) -> Path:
    """The paper's Figure 4: beam origins projected onto the plane normal to each placement's line."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6))
    for ax, spreads, title, unit, scale in ((axes[0], before, "before (nominal model)", "mm", 1e3),
                                            (axes[1], after, "after calibration", "µm", 1e6)):
        for label, s in spreads.items():
            xy = s.projected_m * scale
            ax.scatter(xy[:, 0], xy[:, 1], s=18, label=f"{label}: std {s.std_radius_m * scale:.3g} {unit}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.axhline(0, color="0.8", lw=0.8)
        ax.axvline(0, color="0.8", lw=0.8)
        ax.set_title(title)
        ax.set_xlabel(f"x [{unit}]")
        ax.set_ylabel(f"y [{unit}]")
        ax.legend(fontsize=8)
    return _save(fig, path)


def residuals(rows: list[dict], labels: tuple[str, ...], threshold: float, path: Path) -> Path:
    """Per joint set: the residual [µm] and the whitened residual, coloured by placement."""
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.6), sharex=True)
    x = np.arange(1, len(rows) + 1)
    colours = {lab: f"C{i % 10}" for i, lab in enumerate(labels)}
    c = [colours[r["placement"]] for r in rows]
    axes[0].bar(x, [r["residual_m"] * 1e6 for r in rows], color=c)
    axes[0].set_ylabel("residual [µm]")
    w = [r["whitened_residual"] or 0.0 for r in rows]
    axes[1].bar(x, w, color=c)
    axes[1].axhline(threshold, color="k", ls="--", lw=1, label=f"outlier threshold {threshold:.1f}")
    axes[1].set_ylabel("whitened residual")
    axes[1].set_xlabel("joint set")
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours[lab]) for lab in labels]
    axes[0].legend(handles, labels, fontsize=8, ncol=min(len(labels), 6))
    axes[1].legend(fontsize=8)
    return _save(fig, path)


def parameters(names: list[str], std: np.ndarray, units: list[str], corr: np.ndarray, path: Path) -> Path:
    """The 1-sigma of each parameter and their correlation matrix."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), gridspec_kw={"width_ratios": [1, 1.1]})
    axes[0].bar(np.arange(len(names)), std)
    axes[0].set_xticks(np.arange(len(names)), [f"{n}\n[{u}]" for n, u in zip(names, units)], fontsize=8)
    axes[0].set_ylabel("1-sigma")
    axes[0].set_title("parameter uncertainty")
    im = axes[1].imshow(np.nan_to_num(corr), vmin=-1, vmax=1, cmap="RdBu_r")
    axes[1].set_xticks(np.arange(len(names)), names, rotation=45, fontsize=8)
    axes[1].set_yticks(np.arange(len(names)), names, fontsize=8)
    for i in range(len(names)):
        for j in range(len(names)):
            axes[1].text(j, i, f"{corr[i, j]:.2f}", ha="center", va="center", fontsize=7)
    axes[1].set_title("correlation")
    fig.colorbar(im, ax=axes[1], shrink=0.8)
    return _save(fig, path)


def coverage(s_m: np.ndarray, phi_rad: np.ndarray, pidx: np.ndarray, labels: tuple[str, ...],
             q_norm: np.ndarray, joint_names: tuple[str, ...], path: Path) -> Path:
    """The design's coverage: (s, phi) per placement, and each joint's reading within its limits."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for k, lab in enumerate(labels):
        m = pidx == k
        nudge = (k - (len(labels) - 1) / 2) * 3.0        # placements share the grid: shift them apart a little
        axes[0].scatter(s_m[m] * 1e3 + nudge, np.degrees(phi_rad[m]) + nudge, s=30, label=lab, alpha=0.8)
    axes[0].set_xlabel("s along the beam [mm]")
    axes[0].set_ylabel("roll phi about the beam [deg]")
    axes[0].set_title("(s, phi) design (placements shifted 3 mm / 3 deg apart)")
    axes[0].legend(fontsize=8)
    for j in range(q_norm.shape[1]):
        axes[1].scatter(np.full(len(q_norm), j + 1) + (pidx - pidx.mean()) * 0.05, q_norm[:, j], s=14,
                        c=[f"C{k % 10}" for k in pidx])
    axes[1].set_xticks(np.arange(1, len(joint_names) + 1), joint_names, fontsize=8)
    axes[1].set_ylim(-0.05, 1.05)
    axes[1].axhline(0, color="0.6", lw=0.8)
    axes[1].axhline(1, color="0.6", lw=0.8)
    axes[1].set_ylabel("reading within the joint limits (0 = lower, 1 = upper)")
    axes[1].set_title("joint-space coverage")
    return _save(fig, path)


def cross_validation(before_m: np.ndarray, after_m: np.ndarray, path: Path) -> Path:
    """Held-out spread per fold, before and after."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    k = np.arange(1, len(before_m) + 1)
    axes[0].bar(k, before_m * 1e3, color="C3")
    axes[0].set_title("held-out spread, nominal model")
    axes[0].set_ylabel("std radius [mm]")
    axes[1].bar(k, after_m * 1e6, color="C2")
    axes[1].set_title("held-out spread, calibrated (fit without the fold)")
    axes[1].set_ylabel("std radius [µm]")
    for ax in axes:
        ax.set_xlabel("fold")
        ax.set_xticks(k)
    return _save(fig, path)
