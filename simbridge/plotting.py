"""Top-down and side-view plots of a flight: gates, flight path, projectile tracks."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class FlightTrace:
    """What a plot needs of one or more episodes on one course."""

    gate_centres: np.ndarray  # (G, 3)
    gate_yaws: np.ndarray  # (G,)
    gate_half_width_m: float
    paths: list[np.ndarray] = field(default_factory=list)  # per episode (T, 3)
    projectile_tracks: list[np.ndarray] = field(default_factory=list)  # per projectile (T, 3)
    crashes: list[np.ndarray] = field(default_factory=list)  # crash points (3,)
    title: str = ""


def episode_colours(n: int) -> list[tuple[float, float, float, float]]:
    """One colour per episode, far apart (blues and greens, clear of the gates' orange and the projectiles' red)."""
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    return [cmap(0.9 * k / max(1, n - 1)) for k in range(n)]


def plot_trace(trace: FlightTrace, out: str | Path) -> Path:
    """Write a PNG with a top-down (x-y) and a side (x-z) view."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_top, ax_side) = plt.subplots(2, 1, figsize=(10, 7), sharex=True,
                                          gridspec_kw={"height_ratios": [3, 2]})
    h = trace.gate_half_width_m
    for i, (c, yaw) in enumerate(zip(trace.gate_centres, trace.gate_yaws)):
        lat = np.array([-np.sin(yaw), np.cos(yaw)])
        a, b = c[:2] - lat * h, c[:2] + lat * h
        ax_top.plot([a[0], b[0]], [a[1], b[1]], color="tab:orange", lw=4, solid_capstyle="butt")
        ax_top.annotate(str(i + 1), c[:2], textcoords="offset points", xytext=(4, 6), fontsize=8)
        ax_side.plot([c[0], c[0]], [c[2] - h, c[2] + h], color="tab:orange", lw=4, solid_capstyle="butt")
    colours = episode_colours(len(trace.paths))
    for k, (p, colour) in enumerate(zip(trace.paths, colours)):
        label = f"episode {k + 1}" if len(trace.paths) > 1 else "flight path"
        ax_top.plot(p[:, 0], p[:, 1], color=colour, lw=1.2, alpha=0.9, label=label)
        ax_side.plot(p[:, 0], p[:, 2], color=colour, lw=1.2, alpha=0.9)
    for k, p in enumerate(trace.projectile_tracks):
        label = "projectiles" if k == 0 else None
        ax_top.plot(p[:, 0], p[:, 1], color="tab:red", lw=0.8, ls="--", alpha=0.7, label=label)
        ax_side.plot(p[:, 0], p[:, 2], color="tab:red", lw=0.8, ls="--", alpha=0.7)
    for k, c in enumerate(trace.crashes):
        ax_top.plot(c[0], c[1], "kx", ms=8, label="crash" if k == 0 else None)
        ax_side.plot(c[0], c[2], "kx", ms=8)
    ax_top.set_ylabel("y (m)")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.legend(loc="upper left", fontsize=8)
    ax_top.set_title(trace.title or "top view")
    ax_side.set_xlabel("x (m)")
    ax_side.set_ylabel("z (m)")
    ax_side.set_ylim(bottom=0.0)
    for ax in (ax_top, ax_side):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
