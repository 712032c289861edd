"""A picture of an exported file's 3-D scene (``formation export --png``): a few instants side by side, from above.

Floor 5 (the application), second rank of ``formation/``: the file read back
with :func:`formation.foxglove.check.iter_messages` (so the picture shows what
Foxglove gets), drawn with matplotlib (imported when drawing).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from experiment.scenario import Scenario
from formation.foxglove.channels import ROBOTS_TOPIC, _ns, estimate_topic
from formation.foxglove.check import iter_messages
from formation.foxglove.scene import LINK_COLOURS
from formation.results.recovery import figure_windows

__all__ = ["FAULT_MARGIN_S", "draw_scene", "fault_instants"]

#: ``export --png`` of a run with faults: its instants this long before the first fault and after it [s].
FAULT_MARGIN_S = 0.5


def _snapshot_indices(times: Sequence[int], centroid: Sequence[tuple[int, np.ndarray]]) -> list[int]:
    """Indices into ``times``: the first, the middle of the desired centroid's motion, and the last."""
    last = len(times) - 1
    if len(centroid) > 1:
        pos = np.array([c for _, c in centroid])
        moving = np.nonzero(np.any(np.abs(pos - pos[-1]) > 1e-9, axis=1))[0]
        if moving.size:
            t_mid = centroid[min(int(moving[-1]) + 1, len(centroid) - 1)][0] / 2
            mid = int(np.argmin(np.abs(np.asarray(times, dtype=np.float64) - t_mid)))
            return sorted({0, mid, last})
    return sorted({0, last // 2, last})


def fault_instants(scenario: Scenario) -> tuple[list[float], list[str]] | None:
    """Three instants around the run's first fault [s], with what each shows; None when nothing is faulty.

    Just before it starts, in the middle of it, and just after it ends (or the
    run's end, when it lasts to the end): what ``formation export --png``
    draws for a run with faults, instead of the start, middle and end.
    """
    spans = [w for w in figure_windows(scenario) if w[1] > w[0]]  # faults and crashes; switches are instants
    if not spans:
        return None
    start, end, label = min(spans)
    kind, _, target = label.partition(": ")
    what = {"robot down": f"robot {target} down"}.get(kind, f"{kind} {target}" if kind.startswith("link")
                                                      else f"{kind} of robot {target}")
    lasts = end >= scenario.duration
    return ([max(0.0, start - FAULT_MARGIN_S), (start + end) / 2,
             scenario.duration if lasts else min(end + FAULT_MARGIN_S, scenario.duration)],
            [f"just before {what}", f"during {what}", f"the end, {what} still on" if lasts else f"just after {what}"])


def draw_scene(mcap_path: str | os.PathLike[str], png: str | os.PathLike[str], *, observer: int = 1,
               times_s: Sequence[float] | None = None, title: str | None = None,
               captions: Sequence[str] | None = None) -> Path:
    """Draw an exported file's 3-D scene, seen from above (x, y), at a few instants side by side.

    Everything is read back with :func:`iter_messages`, so the picture shows
    what Foxglove gets: robot bodies with their ids (``/world/robots``), robot
    ``observer``'s estimate markers (``/robots/<observer>/estimate``), the
    desired centroid path, centroid and formation (``/desired``) and the links
    coloured by state (``/links``). ``times_s``: the instants [s] (the
    newest message at or before each is drawn); default: the start, the middle
    of the desired centroid's motion, and the end (:func:`fault_instants` picks
    them around a fault). ``captions``: a line under each instant's time.
    ``title``: the figure's title (default: the file's name).
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    observer_topic = estimate_topic(observer)
    frames: dict[str, list[tuple[int, Any]]] = {t: [] for t in ("/world/robots", observer_topic, "/desired", "/links")}
    centroid: list[tuple[int, np.ndarray]] = []
    path_xy = np.zeros((0, 2))
    for topic, t, msg in iter_messages(mcap_path):
        if topic not in frames:
            continue
        frames[topic].append((t, msg))
        if topic == "/desired":
            for e in msg.entities:
                if e.id == "centroid-path" and e.lines:
                    path_xy = np.array([[p.x, p.y] for p in e.lines[0].points]).reshape(-1, 2)
                elif e.id == "centroid" and e.spheres:
                    centroid.append((t, np.array([e.spheres[0].pose.position.x, e.spheres[0].pose.position.y])))
    times = [t for t, _ in frames["/world/robots"]]
    if not times:
        raise ValueError(f"{mcap_path}: no message on {ROBOTS_TOPIC!r} to draw")
    if times_s is None:
        picks = _snapshot_indices(times, centroid)
    else:
        picks = [max(0, int(np.searchsorted(times, _ns(t), side="right")) - 1) for t in times_s]

    def newest(topic: str, idx: int) -> Any:
        best = None
        for t, msg in frames[topic]:
            if t > times[idx]:
                break
            best = msg
        return best

    def body(e: Any) -> Any:  # a sphere in 3-D, the first cylinder in the plane
        return e.spheres[0] if len(e.spheres) else e.cylinders[0]

    def rings(e: Any) -> list[Any]:  # the red ring of a robot isolated, excluded or blocklisted: the other cylinders
        return list(e.cylinders) if len(e.spheres) else list(e.cylinders)[1:]

    def segments(line: Any) -> np.ndarray:
        return np.array([[p.x, p.y] for p in line.points]).reshape(-1, 2, 2)

    xy = [path_xy]
    for _, msg in frames["/world/robots"]:
        xy.append(np.array([[body(e).pose.position.x, body(e).pose.position.y] for e in msg.entities]).reshape(-1, 2))
    for idx in picks:
        est = newest(observer_topic, idx)
        if est is not None:
            xy.append(np.array([[e.spheres[0].pose.position.x, e.spheres[0].pose.position.y]
                                for e in est.entities]).reshape(-1, 2))
    pts = np.concatenate(xy)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    pad = 0.08 * float(max(hi - lo)) + 0.15
    lo, hi = lo - pad, hi + pad

    width = 4.0 * len(picks) * min(1.6, max(0.7, (hi[0] - lo[0]) / (hi[1] - lo[1]) * 1.3))
    fig = Figure(figsize=(width, 6.4), dpi=120)
    axes = fig.subplots(1, len(picks), squeeze=False)[0]
    for ax, idx in zip(axes, picks, strict=True):
        ax.set_facecolor("#1e1e22")
        if len(path_xy):
            ax.plot(path_xy[:, 0], path_xy[:, 1], color="white", alpha=0.45, lw=1.2, zorder=1)
        desired = newest("/desired", idx)
        for e in desired.entities if desired is not None else []:
            if e.id == "formation":
                for line in e.lines:
                    for a, b in segments(line):
                        ax.plot([a[0], b[0]], [a[1], b[1]], color="white", alpha=0.4, lw=0.8, zorder=2)
                for sph in e.spheres:
                    rgb = (sph.color.r, sph.color.g, sph.color.b)
                    ax.add_patch(Circle((sph.pose.position.x, sph.pose.position.y), sph.size.x / 2, facecolor=rgb,
                                        alpha=0.35, edgecolor=rgb, lw=1.0, ls="--", zorder=2))
            elif e.id == "centroid":
                c = e.spheres[0].pose.position
                ax.plot([c.x], [c.y], marker="+", color="white", ms=9, mew=1.5, zorder=2)
        links = newest("/links", idx)
        for e in links.entities if links is not None else []:
            for line in e.lines:
                colour = (line.color.r, line.color.g, line.color.b)
                for a, b in segments(line):
                    ax.plot([a[0], b[0]], [a[1], b[1]], color=colour, lw=2.2, alpha=0.9, zorder=3)
        for e in newest("/world/robots", idx).entities:
            prim = body(e)
            p = prim.pose.position
            ax.add_patch(Circle((p.x, p.y), prim.size.x / 2, facecolor=(prim.color.r, prim.color.g, prim.color.b),
                                alpha=prim.color.a, edgecolor="white", lw=0.8, zorder=4))
            for ring in rings(e):
                ax.add_patch(Circle((p.x, p.y), ring.size.x / 2, facecolor="none", lw=2.4, zorder=4,
                                    edgecolor=(ring.color.r, ring.color.g, ring.color.b), gid="flag-ring"))
            for arrow in e.arrows:  # a unicycle's heading
                q = arrow.pose.orientation
                th = 2.0 * math.atan2(q.z, q.w)
                length = arrow.shaft_length + arrow.head_length
                ax.annotate("", xy=(p.x + length * math.cos(th), p.y + length * math.sin(th)), xytext=(p.x, p.y),
                            arrowprops={"arrowstyle": "-|>", "color": "white", "lw": 1.2}, zorder=6)
            if e.texts:
                ax.annotate(e.texts[0].text, (p.x, p.y), xytext=(6, 6), textcoords="offset points",
                            color="white", fontsize=10, fontweight="bold", zorder=6)
        est = newest(observer_topic, idx)
        marks = np.array([[e.spheres[0].pose.position.x, e.spheres[0].pose.position.y]
                          for e in (est.entities if est is not None else [])]).reshape(-1, 2)
        for e in est.entities if est is not None else []:
            sph = e.spheres[0]
            ax.add_patch(Circle((sph.pose.position.x, sph.pose.position.y), sph.size.x / 2,
                                facecolor=(sph.color.r, sph.color.g, sph.color.b), alpha=0.85,
                                edgecolor="black", lw=0.7, zorder=5))
        if len(marks) > 1 and float(np.ptp(marks, axis=0).max()) < 0.01:
            ax.annotate(f"robot {observer}'s {len(marks)} estimates, all here", tuple(marks[0]), xytext=(10, -4),
                        textcoords="offset points", color="white", fontsize=9, zorder=6)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        caption = captions[picks.index(idx)] if captions is not None and picks.count(idx) == 1 else None
        ax.set_title(f"t = {times[idx] / 1e9:.4g} s" + (f"\n{caption}" if caption else ""))
        ax.set_xlabel("x [m]")
        ax.grid(True, color="#45454a", lw=0.5)
        ax.set_axisbelow(True)
    axes[0].set_ylabel("y [m]")
    grey = "#9a9a9a"
    handles = [
        Line2D([], [], marker="o", ls="", mfc=grey, mec="white", ms=10, label="robot body (true position)"),
        Line2D([], [], marker="o", ls="", mfc=grey, mec="black", ms=6, label=f"robot {observer}'s estimates"),
        Line2D([], [], marker="o", ls="", mfc=(0.6, 0.6, 0.6, 0.35), mec=grey, ms=10, label="desired place"),
        Line2D([], [], color=grey, lw=1.2, label="desired centroid path (+: now)"),
        *(Line2D([], [], color=LINK_COLOURS[k][:3], lw=2.2, label=f"link {k}")
          for k in ("up", "dropped", "lossy", "delayed", "down")),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=9, frameon=False)
    fig.suptitle(f"{title or Path(mcap_path).name}: Foxglove's 3D scene seen from above "
                 "(frame \"world\", metres); colour = robot", fontsize=11)
    fig.tight_layout(rect=(0, 0.09, 1, 0.96))
    out = Path(png)
    fig.savefig(out)
    return out
