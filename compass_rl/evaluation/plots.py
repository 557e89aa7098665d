"""matplotlib figures of flights (paper: the headline figure)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: figures are written to files
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from compass_rl.config import COMM_RADIUS  # noqa: E402
from compass_rl.evaluation.metrics import Trajectory, nn_cv_series  # noqa: E402


def _graph_segments(pos: np.ndarray, r_c: float) -> np.ndarray:
    if r_c <= 0:
        return np.empty((0, 2, 2))
    pairs = cKDTree(pos).query_pairs(r_c, output_type="ndarray")
    return pos[pairs]


def headline_figure(traj: Trajectory, *, r_c: float = COMM_RADIUS, title: str = "",
                    snapshots: tuple[float, ...] | None = None):
    """The fleet at three times with its communication graph and the centre-of-mass path
    (red), every robot's speed over time, and the NN-distance CV over time.

    Args:
        traj: the flight.
        r_c: radius of the drawn communication graph.
        title: figure title (e.g. the command).
        snapshots: times in seconds to draw (default: start, middle, end).

    Returns:
        The matplotlib ``Figure``.
    """
    times = traj.times
    if snapshots is None:
        snapshots = (0.0, times[-1] / 2, times[-1])
    idx = [int(np.argmin(np.abs(times - t))) for t in snapshots]
    fig = plt.figure(figsize=(12, 5.5), constrained_layout=True)
    grid = fig.add_gridspec(2, 2, width_ratios=(1.3, 1))
    ax = fig.add_subplot(grid[:, 0])
    n = traj.pos.shape[1]
    size = max(1.0, 30.0 / np.sqrt(n))
    for k in idx:
        p = traj.pos[k]
        ax.add_collection(LineCollection(_graph_segments(p, r_c), colors="0.6", linewidths=0.3))
        ax.scatter(p[:, 0], p[:, 1], s=size, c="k", zorder=3)
        ax.annotate(f"{times[k]:.0f} s", (p[:, 0].mean(), p[:, 1].max() + 1.0), fontsize=9,
                    color="0.3", ha="center", va="bottom")
    com = traj.pos.mean(axis=1)
    ax.plot(com[:, 0], com[:, 1], color="red", linewidth=1.5, zorder=4, label="centre of mass")
    ax.plot(com[idx, 0], com[idx, 1], "x", color="red", zorder=5)
    # where the commanded heading and speed would have taken the centre of mass
    heading = np.radians(np.nan_to_num(np.asarray(traj.target_heading, dtype=float)))
    speed = np.asarray(traj.target_speed, dtype=float)
    dt = np.diff(times, prepend=times[0])
    commanded = com[0] + np.cumsum(np.stack([speed * np.sin(heading), speed * np.cos(heading)],
                                            axis=-1) * dt[:, None], axis=0)
    ax.plot(commanded[:, 0], commanded[:, 1], "--", color="tab:green", linewidth=1.2, zorder=4,
            label=f"commanded ({_heading_text(traj.target_heading[-1])}, "
                  f"{traj.target_speed[-1]:.1f} m/s)")
    flown = (com[-1] - com[max(0, len(com) - 1 - int(round(1.0 / max(dt[-1], 1e-9))))])
    ax.annotate(f"flown {np.degrees(np.arctan2(flown[0], flown[1])) % 360:.0f}°, "
                f"{np.linalg.norm(flown) / min(1.0, times[-1] or 1.0):.1f} m/s (last 1 s)",
                (com[-1, 0], com[-1, 1]), fontsize=8, color="red", xytext=(4, -10),
                textcoords="offset points")
    ax.set_aspect("equal")
    ax.autoscale()
    ax.margins(0.05, 0.12)
    ax.set_xlabel("x, east [m]")
    ax.set_ylabel("y, north [m]")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or f"N = {n}")
    speed = np.linalg.norm(traj.vel, axis=-1)
    ax_s = fig.add_subplot(grid[0, 1])
    ax_s.plot(times, speed, color="k", alpha=min(1.0, 8.0 / n + 0.02), linewidth=0.5)
    ax_s.plot(times, traj.target_speed, "--", color="tab:green", label="commanded")
    ax_s.set_ylabel("speed [m/s]")
    ax_s.legend(loc="best", fontsize=8)
    ax_c = fig.add_subplot(grid[1, 1], sharex=ax_s)
    ax_c.plot(times, nn_cv_series(traj), color="tab:blue")
    ax_c.set_ylabel("NN-distance CV")
    ax_c.set_xlabel("time [s]")
    return fig


def flight_animation(traj: Trajectory, path: str | Path, *, r_c: float = COMM_RADIUS, title: str = "",
                     fps: int = 10, every: int = 2, progress: bool = True) -> Path:
    """A GIF of the flight: the fleet and its communication graph, robots coloured by speed,
    the centre-of-mass path so far, and the commanded heading as an arrow. One frame per
    ``every`` states, ``fps`` frames per second; written atomically.

    The figure is laid out and drawn once; each frame redraws only what moves (graph,
    robots, path, arrow, title) over that background, and every pixel takes its nearest
    colour of one 256-colour palette fitted to the first and the last frame (no dithering),
    so consecutive frames differ only where the fleet moved. ``progress``: a tqdm bar over
    the frames (stderr).
    """
    from PIL import Image
    from tqdm.auto import tqdm

    path = Path(path)
    frames = list(range(0, traj.pos.shape[0], max(1, every)))
    speed = np.linalg.norm(traj.vel, axis=-1)
    com = traj.pos.mean(axis=1)
    lo, hi = traj.pos.reshape(-1, 2).min(0) - 2, traj.pos.reshape(-1, 2).max(0) + 2
    fig, ax = plt.subplots(figsize=(6, 6), constrained_layout=True)
    try:
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_xlabel("x, east [m]")
        ax.set_ylabel("y, north [m]")
        # the graph as one line broken by NaNs: one path to draw, not one per edge
        (edges,) = ax.plot([], [], color="0.7", linewidth=0.3, solid_capstyle="butt", zorder=1)
        size = max(2.0, 40.0 / np.sqrt(traj.pos.shape[1]))
        dots = ax.scatter(traj.pos[0, :, 0], traj.pos[0, :, 1], s=size, c=speed[0],
                          cmap="viridis", vmin=0.0, vmax=max(float(speed.max()), 1e-6), zorder=3)
        fig.colorbar(dots, ax=ax, shrink=0.7, label="speed [m/s]")
        (trail,) = ax.plot([], [], color="red", linewidth=1.2, zorder=4)
        label = ax.set_title(title)
        arrow = ax.annotate("", xy=(0.0, 0.0), xytext=(0.0, 0.0), zorder=5,
                            arrowprops={"arrowstyle": "->", "color": "tab:green"})
        moving = (edges, dots, trail, arrow, label)  # in drawing order

        def update(k):
            segments = _graph_segments(traj.pos[k], r_c)
            broken = np.concatenate([segments, np.full((len(segments), 1, 2), np.nan)], axis=1)
            edges.set_data(broken[..., 0].ravel(), broken[..., 1].ravel())
            dots.set_offsets(traj.pos[k])
            dots.set_array(speed[k])
            trail.set_data(com[: k + 1, 0], com[: k + 1, 1])
            heading, target = traj.target_heading[k], traj.target_speed[k]
            shown = bool(np.isfinite(heading) and target > 0)
            arrow.set_visible(shown)
            if shown:
                h = np.radians(heading)
                arrow.xy = (com[k, 0] + 6 * np.sin(h), com[k, 1] + 6 * np.cos(h))
                arrow.set_position((com[k, 0], com[k, 1]))
            label.set_text(f"{title}  t = {k * traj.dt:.1f} s  commanded "
                           f"{_heading_text(heading)}, {target:.1f} m/s")

        # lay the figure out once (for the first frame's title), then keep that layout
        update(frames[0])
        fig.canvas.draw()
        fig.set_layout_engine("none")
        for artist in moving:
            artist.set_animated(True)
        fig.canvas.draw()
        background = fig.canvas.copy_from_bbox(fig.bbox)

        def render(k) -> np.ndarray:
            """Frame ``k`` as ``[H, W]`` packed colours (uint32 0xBBGGRR), a new array."""
            update(k)
            fig.canvas.restore_region(background)
            for artist in moving:
                if artist.get_visible():
                    ax.draw_artist(artist)
            rgba = np.asarray(fig.canvas.buffer_rgba())
            return rgba.view("<u4")[..., 0] & 0xFFFFFF

        # one palette for every frame, fitted to the first and the last frame
        sample = np.concatenate([render(frames[0]), render(frames[-1])])
        palette = _Palette(Image.fromarray(_unpack(sample)).quantize(
            colors=256, method=Image.Quantize.MEDIANCUT).getpalette())
        height, width = sample.shape[0] // 2, sample.shape[1]

        def gif_frames():
            for k in tqdm(frames, desc="animating", unit="frame", disable=not progress):
                image = Image.frombytes("P", (width, height), palette.indices(render(k)).tobytes())
                image.putpalette(palette.rgb)
                yield image

        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            images = gif_frames()  # rendered while Pillow writes them
            next(images).save(tmp, format="GIF", save_all=True, append_images=images,
                              duration=int(1000 / fps), loop=0, optimize=False)
            os.replace(tmp, path)
        finally:
            Path(tmp).unlink(missing_ok=True)
    finally:
        plt.close(fig)
    return path


def _unpack(packed: np.ndarray) -> np.ndarray:
    """Packed colours (uint32 0xBBGGRR) as ``[..., 3]`` uint8 RGB."""
    return np.stack([packed & 255, (packed >> 8) & 255, (packed >> 16) & 255],
                    axis=-1).astype(np.uint8)


class _Palette:
    """A fixed GIF palette and the exact nearest-colour index of every colour met (a lookup
    table over all 2**24 colours, filled as frames bring new ones)."""

    def __init__(self, rgb: list[int]):
        self.rgb = list(rgb)
        self._tree = cKDTree(np.asarray(self.rgb, dtype=float).reshape(-1, 3))
        self._index = np.zeros(1 << 24, dtype=np.uint8)
        self._known = np.zeros(1 << 24, dtype=bool)

    def indices(self, packed: np.ndarray) -> np.ndarray:
        """The palette index of every packed colour (uint32 0xBBGGRR), uint8 of its shape."""
        new = packed[~self._known[packed]]
        if new.size:
            new = np.unique(new)
            self._index[new] = self._tree.query(_unpack(new).astype(float))[1]
            self._known[new] = True
        return self._index[packed]


def _heading_text(heading) -> str:
    return "stop" if heading is None or not np.isfinite(heading) else f"{float(heading):.0f}°"


def save_figure(fig, path: str | Path) -> Path:
    """Write ``fig`` atomically (temp file, then rename) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=120)
    tmp.replace(path)
    plt.close(fig)
    return path


#: The panels of :func:`training_curves`: (scalar name, axis label).
CURVES = (("train/loss", "BC loss"), ("eval/heading_error_deg", "val heading error [deg]"),
          ("eval/fragments", "val fragments"), ("train/beta", "DAgger beta"),
          ("train/lr", "learning rate"))


def read_scalars(folder: str | Path) -> dict[str, list[tuple[float, float]]]:
    """torchrl CSVLogger scalars under ``folder`` (``<out_dir>/logs/scalars``):
    ``{"train/loss": [(step, value), ...]}``, the newest value per step kept (a resumed
    run logs its retrained epochs again)."""
    out = {}
    for path in sorted(Path(folder).glob("*/*.csv")):
        by_step = {}
        for line in path.read_text().splitlines():
            parts = line.split(",")
            try:
                by_step[float(parts[0])] = float(parts[1])
            except (IndexError, ValueError):
                continue  # a header or a line cut by a kill
        out[f"{path.parent.name}/{path.stem}"] = sorted(by_step.items())
    return out


def training_curves(series: dict[str, list[tuple[float, float]]], *, title: str = ""):
    """One panel per :data:`CURVES` entry the run logged, against the update step."""
    shown = [(k, label) for k, label in CURVES if series.get(k)]
    fig, axes = plt.subplots(len(shown) or 1, 1, figsize=(6, 1.8 * max(len(shown), 1)),
                             sharex=True, squeeze=False)
    for ax, (key, label) in zip(axes[:, 0], shown):
        steps, values = zip(*series[key])
        ax.plot(steps, values, marker="." if len(steps) < 50 else None)
        ax.set_ylabel(label, fontsize=8)
        if key == "train/lr":
            ax.ticklabel_format(axis="y", style="sci", scilimits=(0, 0))
    axes[-1, 0].set_xlabel("update")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return fig
