"""Plots of a run: learning curves, bird's-eye episode views, egocentric strips.

Host-side (numpy + matplotlib, Agg backend); nothing here is jitted.
"""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.patches as mpatches  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from s2d_jax.envs.semantics import COLOR_RGB  # noqa: E402
from s2d_jax.interface import CATEGORIES, COLORS  # noqa: E402


def plot_curves(history: dict[str, list[tuple[int, float]]], path: str, title: str) -> None:
    """One panel per metric name: ``history[name] = [(step, value), ...]``."""
    names = [n for n, v in history.items() if v]
    if not names:
        return
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    for ax, name in zip(axes.flat, names):
        steps, vals = zip(*history[name])
        ax.plot(steps, vals, lw=1.5)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()))  # room for the title
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _draw_scene(ax, center, half, category, color, valid, mention=None):
    for s in np.flatnonzero(valid):
        cx, cy = center[s, :2]
        hx, hy = half[s, :2]
        rgb = COLOR_RGB[int(color[s])]
        landmark = int(category[s]) > 0
        rect = mpatches.Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy,
                                  facecolor=rgb if landmark else (0.78, 0.78, 0.8),
                                  edgecolor="k" if landmark else (0.6, 0.6, 0.62),
                                  lw=1.2 if (mention is not None and mention[s]) else 0.4,
                                  alpha=0.95 if landmark else 0.6, zorder=1)
        ax.add_patch(rect)
        if landmark:
            label = f"{COLORS[int(color[s])]} {CATEGORIES[int(category[s])]}"
            weight = "bold" if (mention is not None and mention[s]) else "normal"
            ax.text(cx, cy + hy + 1.5, label, fontsize=5, ha="center", va="bottom",
                    weight=weight, zorder=3, clip_on=True)


def plot_birdseye(episodes: list[dict], path: str, radius: float = 20.0) -> None:
    """Bird's-eye panels like the paper's qualitative figure.

    Each dict holds numpy arrays: scene (center, half, category, color, valid),
    mention [S], reference [R, 3] (valid rows), path [T+1, 3] (valid rows),
    goal [3], instruction str, success bool, ne float.
    """
    n = len(episodes)
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 5.8 * rows), squeeze=False)
    for ax, ep in zip(axes.flat, episodes):
        sc = ep["scene"]
        _draw_scene(ax, sc["center"], sc["half"], sc["category"], sc["color"], sc["valid"],
                    ep.get("mention"))
        ref, pth, goal = ep["reference"], ep["path"], ep["goal"]
        ax.plot(ref[:, 0], ref[:, 1], "--", color="tab:blue", lw=1.5, label="reference",
                zorder=4)
        ax.plot(pth[:, 0], pth[:, 1], "-", color="tab:red", lw=1.8, label="agent", zorder=5)
        ax.plot(*pth[0, :2], "o", color="tab:green", ms=7, label="start", zorder=6)
        ax.plot(*goal[:2], "*", color="gold", mec="k", ms=13, label="goal", zorder=6)
        ax.add_patch(mpatches.Circle(goal[:2], radius, fill=False, ls=":", color="k", zorder=4))
        pts = np.concatenate([ref[:, :2], pth[:, :2], goal[None, :2]])
        lo, hi = pts.min(0) - 35, pts.max(0) + 35
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        verdict = "SUCCESS" if ep["success"] else "FAILURE"
        ax.set_title(f"{verdict}  NE={ep['ne']:.1f} m", fontsize=9,
                     color="tab:green" if ep["success"] else "tab:red")
        ax.text(0.01, -0.02, _wrap(ep["instruction"], 70), transform=ax.transAxes,
                fontsize=6, va="top")
        ax.tick_params(labelsize=6)
        ax.legend(fontsize=6, loc="upper right")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_frame_strip(frames: np.ndarray, key_frames: list[int], prompt_text: str,
                     instruction: str, path: str, step: int) -> None:
    """Egocentric RGB frames ``[T, H, W, 3]`` with the DTA key frames of ``step`` marked."""
    t = len(frames)
    cols = min(t, 8)
    rows = math.ceil(t / cols)
    fig = plt.figure(figsize=(2.0 * cols + 4.5, 2.1 * rows + 0.6))
    grid = fig.add_gridspec(rows, cols + 3)
    for i in range(t):
        ax = fig.add_subplot(grid[i // cols, i % cols])
        ax.imshow(np.clip(frames[i], 0, 1), interpolation="nearest")
        key = i in key_frames
        ax.set_title(("KEY " if key else "") + f"t={i}" + (" (now)" if i == step else ""),
                     fontsize=7, color="tab:red" if key else "k")
        for sp in ax.spines.values():
            sp.set_edgecolor("tab:red" if key else "0.7")
            sp.set_linewidth(3 if key else 0.5)
        ax.set_xticks([])
        ax.set_yticks([])
    tax = fig.add_subplot(grid[:, cols:])
    tax.axis("off")
    prompt = "\n".join(_wrap(part, 60) for part in prompt_text.replace("}, {", "},\n{")
                        .splitlines())
    tax.text(0, 1, "instruction:\n" + _wrap(instruction, 45) + "\n\nstructured prompt at t="
             f"{step}:\n" + prompt, va="top", family="monospace", fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _wrap(text: str, width: int) -> str:
    words, lines, cur = text.split(), [], ""
    for w in words:
        if len(cur) + len(w) + 1 > width:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}".strip()
    lines.append(cur)
    return "\n".join(lines)
