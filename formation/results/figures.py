"""The paper's figures from a trace, as PNG: Fig. 2, 3 and 4 (section VII).

Floor 5 (the application): a trace in, PNG files out.

Every figure has a ``build_*`` function (trace in, :class:`matplotlib.figure.Figure`
out, no pyplot state) and a wrapper of the old name that saves it as PNG.
Any dimension n >= 1 is drawn: for n = 1 paths are positions against time, for
n = 2 they are drawn in the plane, for n = 3 in a 3-D axes, and for n > 3 the
first three coordinates are drawn (the titles say it is a projection). A trace
may be as short as one step, and its ``xhat`` may hold fewer steps than ``t``
(``xhat_step``).

Time windows (topology switches, link faults, ...) are ``(start, end, label)``
tuples in seconds: :func:`error_norms` and :func:`fig4_task_errors` shade each
one (clipped to the trace), plus a thin vertical line at the start of each
window whose label starts with "switch" (a window of zero width, an instant,
is only that line). A label ``"KIND: TARGET"`` (``"link drop: 1-2"``,
``"robot down: 3"``) names what the window acts on: the colour is the kind's
own (:data:`KIND_COLOURS`, the same in every run), the shaded span is marked
with the target, and the legend has one entry per kind listing its targets.

:func:`draw_all` ``note``: a line every figure's title ends with (an
interrupted run says so); every PNG also carries its title as metadata.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

import matplotlib

matplotlib.use("Agg")
import numpy as np  # noqa: E402
from matplotlib.artist import Artist  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from mpl_toolkits.mplot3d import Axes3D  # noqa: E402  (its import registers projection="3d")

from formation.results.metrics import task_deviations  # noqa: E402
from formation.results.trace import Trace  # noqa: E402

# Fig. 2 draws one row per robot; past this many robots only the first ones are drawn.
FIG2_MAX_ROBOTS = 10
FIGURES = ("fig2_estimates.png", "fig3_paths.png", "fig4_task_errors.png", "errors.png")
DPI = 110
# Fig. 4 gives every line of a panel its own legend entry up to this many lines.
LEGEND_MAX_LINES = 12
# Fig. 3 writes robot ids next to the desired positions up to this many robots.
ID_LABEL_MAX_ROBOTS = 20
#: The colour of each kind of window, the same in every run (a fault kind looks the same in every figure).
KIND_COLOURS = {"switch": "tab:gray", "link drop": "tab:red", "link loss": "gold", "link delay": "tab:cyan",
                "robot down": "tab:purple", "actuator stuck": "tab:brown", "actuator bias": "tab:pink",
                "link burst": "orange", "link jitter": "lightseagreen", "sensor bias": "olivedrab",
                "sensor drift": "darkkhaki", "noise burst": "slateblue", "lie": "crimson"}
# A kind not listed above gets one of these, chosen by its name (also the same in every run).
WINDOW_COLOURS = ("tab:olive", "tab:blue", "tab:green", "tab:orange", "darkslategray", "peru")
WINDOW_ALPHA = 0.15
# The legend lists at most this many targets per kind ("link drop: 1-2, 2-3, ... (+4)").
LEGEND_MAX_TARGETS = 4
# Shaded spans are marked with their target up to this many windows on an axes.
SPAN_LABEL_MAX = 16

Window = tuple[float, float | None, str]


# ------------------------------------------------------------------------ helpers
def _coord_name(c: int) -> str:
    return "xyz"[c] if c < 3 else f"q{c + 1}"


def _projection_note(dim: int) -> str:
    return f"projection onto (x, y, z) of the {dim}-D positions" if dim > 3 else ""


def _estimates(trace: Trace) -> tuple[np.ndarray, np.ndarray]:
    """``(times, xhat)`` of the steps the trace's ``xhat`` holds (tolerates a bad ``xhat_step``)."""
    m = min(len(trace.xhat), len(np.atleast_1d(trace.xhat_step)))
    steps = np.clip(np.asarray(np.atleast_1d(trace.xhat_step)[:m], dtype=np.int64), 0, len(trace.t) - 1)
    return trace.t[steps], trace.xhat[:m]


def _line_kw(points: int) -> dict[str, Any]:
    """Markers on lines too short to show as lines."""
    return {"marker": ".", "ms": 3} if points < 3 else {}


def _snapshot_steps(trace: Trace) -> list[int]:
    """Three steps spread over the part of the run where the desired centroid moves (fewer if equal)."""
    last = len(trace.t) - 1
    moving = np.nonzero(np.any(np.abs(trace.sigma1_d - trace.sigma1_d[-1]) > 1e-9, axis=1))[0]
    k_end = min(int(moving[-1]) + 1, last) if moving.size else last
    return sorted({int(round(frac * k_end)) for frac in (0.0, 0.5, 1.0)})


def _spokes(centre: np.ndarray, points: np.ndarray) -> list[np.ndarray]:
    """Per coordinate, one NaN-separated polyline of the segments centre -> every point."""
    n_pts, d = points.shape
    seg = np.full((n_pts, 3, d), np.nan)
    seg[:, 0] = centre
    seg[:, 1] = points
    flat = seg.reshape(-1, d)
    return [flat[:, c] for c in range(d)]


def _normalize_windows(windows: Sequence[Window], t0: float, t1: float) -> list[tuple[float, float, str, float]]:
    """``(start, end, label, raw_start)`` of every window that overlaps [t0, t1], clipped to it."""
    out = []
    for w in windows:
        try:
            start, end, label = w
        except (TypeError, ValueError) as exc:
            raise ValueError(f"a window must be (start, end, label); got {w!r}") from exc
        start = float(start)
        end = math.inf if end is None else float(end)
        if math.isnan(start) or math.isnan(end) or end < start:
            raise ValueError(f"window {w!r}: needs start <= end")
        if start > t1 or end < t0:
            continue
        out.append((max(start, t0), min(end, t1), str(label), start))
    return out


def window_kind(label: str) -> tuple[str, str]:
    """``"link drop: 1-2"`` -> ``("link drop", "1-2")``; a label without a target is its own kind."""
    kind, sep, target = label.partition(": ")
    return (kind, target) if sep else (label, "")


def kind_colour(kind: str) -> str:
    """The colour of a kind of window: :data:`KIND_COLOURS`, else one of the spare ones by the kind's name."""
    if kind in KIND_COLOURS:
        return KIND_COLOURS[kind]
    return WINDOW_COLOURS[zlib.crc32(kind.encode()) % len(WINDOW_COLOURS)]


def _shade(ax: Axes, trace: Trace, windows: Sequence[Window], *, mark: bool = True) -> list[Artist]:
    """Shade ``windows`` on ``ax`` (clipped to the trace); one legend handle per kind shown, naming its targets.

    A window of zero width (an instant, e.g. a switch given as ``(at, at, "switch")``)
    is a thin vertical line, and so is the start of every window labelled "switch...".
    With ``mark``, each shaded span is labelled with its target at the top of the axes.
    """
    t0, t1 = float(trace.t[0]), float(trace.t[-1])
    shown = _normalize_windows(windows, t0, t1)
    kinds: dict[str, tuple[bool, list[str]]] = {}  # kind -> (any window shaded, its targets in order)
    marks: dict[tuple[float, str], list[str]] = {}  # (start, kind) -> targets: one mark where windows start together
    for start, end, label, raw_start in shown:
        kind, target = window_kind(label)
        colour = kind_colour(kind)
        shaded = end > start
        if shaded:
            ax.axvspan(start, end, color=colour, alpha=WINDOW_ALPHA, lw=0, gid="window")
            if target:
                marks.setdefault((start, kind), []).append(target)
        if (kind.lower().startswith("switch") or not shaded) and t0 <= raw_start <= t1:
            ax.axvline(raw_start, color=colour, lw=0.8, alpha=0.9, gid="window-line")
        any_shaded, targets = kinds.get(kind, (False, []))
        if target and target not in targets:
            targets.append(target)
        kinds[kind] = (any_shaded or shaded, targets)
    if mark and len(marks) <= SPAN_LABEL_MAX:
        for (start, kind), targets in marks.items():
            ax.text(start, 0.99, f" {', '.join(targets)}", transform=ax.get_xaxis_transform(), rotation=90,
                    va="top", ha="left", fontsize=6, color=kind_colour(kind), gid="window-label")
    handles: list[Artist] = []
    for kind, (shaded, targets) in kinds.items():
        more = len(targets) - LEGEND_MAX_TARGETS
        label = kind if not targets else (f"{kind}: {', '.join(targets[:LEGEND_MAX_TARGETS])}"
                                          + (f", ... (+{more})" if more > 0 else ""))
        handles.append(Patch(facecolor=kind_colour(kind), alpha=max(WINDOW_ALPHA, 0.3), label=label) if shaded
                       else Line2D([], [], color=kind_colour(kind), lw=0.8, label=label))
    return handles


def _title(fig: Figure) -> str:
    """The figure's title: its suptitle, else its axes' titles."""
    return fig.get_suptitle() or " | ".join(t for ax in fig.axes if (t := ax.get_title()))


def _save(fig: Figure, path: str | Path, note: str | None = None) -> None:
    """Save as PNG, the title (with ``note`` appended, e.g. an interrupted run's) also in the PNG's metadata."""
    if note:
        title = fig.get_suptitle()
        fig.suptitle(f"{title}\n({note})" if title else f"({note})", fontsize=10)
    fig.savefig(path, dpi=DPI, metadata={"Title": _title(fig)})


# --------------------------------------------------------------------------- Fig. 2
def build_fig2_estimates(trace: Trace) -> Figure:
    """Every robot's estimate of every robot's coordinates against the truth (Fig. 2)."""
    n_agents, dim = trace.x.shape[1], trace.x.shape[2]
    rows, cols = min(n_agents, FIG2_MAX_ROBOTS), min(dim, 3)
    th, xhat = _estimates(trace)
    fig = Figure(figsize=(max(4.0 * cols, 7.0), 1.6 * rows + 0.9), layout="constrained")
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False)
    for j in range(rows):
        for c in range(cols):
            ax = axes[j, c]
            for k in range(n_agents):
                ax.plot(th, xhat[:, k, j, c], lw=0.9, **_line_kw(len(th)),
                        label=f"robot {k + 1}" if (j == 0 and c == 0 and n_agents <= 10) else None)
            ax.plot(trace.t, trace.x[:, j, c], "k--", lw=1.2, **_line_kw(len(trace.t)),
                    label="true" if j == c == 0 else None)
            ax.set_ylabel(f"{_coord_name(c)}$_{{{j + 1}}}$ [m]")
    for c in range(cols):
        axes[-1, c].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=6, ncol=3, loc="best")
    title = "Fig. 2: estimates $^k\\hat x_j$ of every robot k against the true $x_j$ (dashed)"
    notes = []
    if rows < n_agents:
        notes.append(f"robots 1-{rows} of {n_agents}")
    if cols < dim:
        notes.append(f"coordinates x, y, z of {dim}")
    fig.suptitle(title + (f"\n({'; '.join(notes)})" if notes else ""), fontsize=10)
    return fig


def fig2_estimates(trace: Trace, path: str | Path, *, note: str | None = None) -> None:
    """Save :func:`build_fig2_estimates` as PNG (``note``: see :func:`draw_all`)."""
    _save(build_fig2_estimates(trace), path, note)


# --------------------------------------------------------------------------- Fig. 3
def _draw_desired(ax: Axes, trace: Trace, mode: str) -> None:
    """Desired centroid path, and at a few times each robot's desired position with spokes from the centroid."""
    des = trace.desired_positions()
    n_agents = des.shape[1]
    d = 1 if mode == "time" else (2 if mode == "plane" else 3)
    s1 = trace.sigma1_d
    if mode == "time":
        ax.plot(trace.t, s1[:, 0], "k-", lw=1, label="desired centroid", **_line_kw(len(trace.t)))
        ax.plot(trace.t, des[:, :, 0], color="0.6", lw=0.6, alpha=0.7)
        ax.plot([], [], color="0.6", lw=0.6, label="desired positions")
    else:
        ax.plot(*(s1[:, c] for c in range(d)), "k-", lw=1, label="desired centroid", **_line_kw(len(trace.t)))
    colours = ("tab:blue", "tab:orange", "tab:green")
    for k, colour in zip(_snapshot_steps(trace), colours, strict=False):
        if mode == "time":
            centre = np.array([trace.t[k], s1[k, 0]])
            pts = np.column_stack([np.full(n_agents, trace.t[k]), des[k, :, 0]])
        else:
            centre, pts = s1[k, :d], des[k, :, :d]
        ax.plot(*_spokes(centre, pts), "-", color=colour, lw=0.6, alpha=0.7)
        ax.plot(*(pts[:, c] for c in range(pts.shape[1])), "o", ls="none", color=colour, ms=4,
                label=f"t = {trace.t[k]:.1f} s")
        ax.plot(*([v] for v in centre), "+", color=colour, ms=7)
        if n_agents <= ID_LABEL_MAX_ROBOTS:
            for i in range(n_agents):
                if d == 3:  # "space": the axes were made with projection="3d"
                    cast(Axes3D, ax).text(*pts[i], f" {i + 1}", color=colour, fontsize=7)
                else:
                    ax.annotate(str(i + 1), pts[i], xytext=(3, 3), textcoords="offset points",
                                color=colour, fontsize=7)


def _draw_paths(ax: Axes, trace: Trace, mode: str, estimator: int) -> None:
    """True paths (dotted, start and end marked) and one robot's estimates of them (solid)."""
    x, n_agents = trace.x, trace.x.shape[1]
    th, xhat = _estimates(trace)
    e = estimator - 1
    for j in range(n_agents):
        colour = f"C{j % 10}"
        if mode == "time":
            true_xy: tuple[np.ndarray, ...] = (trace.t, x[:, j, 0])
            est_xy: tuple[np.ndarray, ...] = (th, xhat[:, e, j, 0])
        else:
            d = 2 if mode == "plane" else 3
            true_xy = tuple(x[:, j, c] for c in range(d))
            est_xy = tuple(xhat[:, e, j, c] for c in range(d))
        ax.plot(*true_xy, ":", color=colour, lw=1.4, **_line_kw(len(trace.t)))
        if len(th):
            ax.plot(*est_xy, "-", color=colour, lw=0.9, **_line_kw(len(th)),
                    label=f"robot {j + 1}" if n_agents <= 10 else None)
        ax.plot(*([v[0]] for v in true_xy), "s", color=colour, ms=5, mec="k", mew=0.5)
        ax.plot(*([v[-1]] for v in true_xy), "o", color=colour, ms=5, mec="k", mew=0.5)
    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Line2D([], [], ls=":", color="k", lw=1.4, label="true path"),
        Line2D([], [], ls="-", color="k", lw=0.9, label=f"estimated by robot {estimator}"),
        Line2D([], [], ls="none", marker="s", color="0.5", mec="k", mew=0.5, ms=5, label="start"),
        Line2D([], [], ls="none", marker="o", color="0.5", mec="k", mew=0.5, ms=5, label="end"),
    ]
    ax.legend(handles=handles, **_fig3_legend_kw(mode, len(handles)))


def _fig3_legend_kw(mode: str, entries: int) -> dict[str, Any]:
    """Inside the axes in 1-D and 2-D; under a 3-D axes, where it would hide the view."""
    if mode != "space":
        return {"fontsize": 7}
    return {"fontsize": 7, "loc": "upper center", "bbox_to_anchor": (0.5, 0.0),
            "ncol": max(1, min(4, (entries + 1) // 2))}


def build_fig3_paths(trace: Trace, estimator: int = 1) -> Figure:
    """Desired centroid and formation (left); real paths and one robot's estimated paths (right).

    n = 1: positions against time; n = 2: the plane; n >= 3: a 3-D axes (for
    n > 3, the first three coordinates, and the titles say so).
    """
    n_agents, dim = trace.x.shape[1], trace.x.shape[2]
    if not 1 <= estimator <= n_agents:
        raise ValueError(f"estimator must be a robot id in 1..{n_agents}; got {estimator}")
    mode = "time" if dim == 1 else ("plane" if dim == 2 else "space")
    if mode == "space":  # constrained layout misjudges 3-D axes: place them by hand
        fig = Figure(figsize=(12, 6.5))
        fig.subplots_adjust(left=0.0, right=0.95, bottom=0.1, top=0.93, wspace=0.08)
    else:
        fig = Figure(figsize=(11, 5), layout="constrained")
    kw = {"projection": "3d"} if mode == "space" else {}
    left = fig.add_subplot(1, 2, 1, **kw)
    right = fig.add_subplot(1, 2, 2, **kw)
    _draw_desired(left, trace, mode)
    _draw_paths(right, trace, mode, estimator)
    left_title = "Desired centroid and formation"
    right_title = f"Real paths (dotted) and as estimated by robot {estimator} (solid)"
    if mode == "time":
        left_title = "Desired centroid and positions (1-D: against time)"
        right_title = f"Real positions (dotted) and as estimated by robot {estimator} (solid)"
    note = _projection_note(dim)
    if note:
        left_title += f"\n({note})"
        right_title += f"\n({note})"
    left.set_title(left_title, fontsize=10)
    right.set_title(right_title, fontsize=10)
    handles, _ = left.get_legend_handles_labels()
    left.legend(**{**_fig3_legend_kw(mode, len(handles)), "fontsize": 8 if mode != "space" else 7})
    for ax in (left, right):
        if mode == "time":
            ax.set_xlabel("t [s]")
            ax.set_ylabel("x [m]")
        else:
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
        if mode == "plane":
            ax.axis("equal")
        elif mode == "space":
            ax3 = cast(Axes3D, ax)  # made with projection="3d" above
            ax3.set_zlabel("z [m]")
            ax3.set_aspect("equal")
            ax3.set_box_aspect(None, zoom=0.9)  # room for the z label
    return fig


def fig3_paths(trace: Trace, path: str | Path, estimator: int = 1, *, note: str | None = None) -> None:
    """Save :func:`build_fig3_paths` as PNG (``note``: see :func:`draw_all`)."""
    _save(build_fig3_paths(trace, estimator), path, note)


# --------------------------------------------------------------------------- Fig. 4
def _pair_style(pairs: int, dim: int, j: int, c: int) -> dict[str, Any]:
    cmap = matplotlib.colormaps["tab10" if pairs <= 10 else "tab20"]
    return {"color": cmap(j % cmap.N), "ls": ("-", "--", ":", "-.")[min(c, 3)]}


def build_fig4_task_errors(trace: Trace, *, windows: Sequence[Window] = ()) -> Figure:
    r"""Components of :math:`\tilde\sigma_1` and :math:`\tilde\sigma_2` over time (Fig. 4), windows shaded."""
    n_agents, dim = trace.x.shape[1], trace.x.shape[2]
    s1, s2 = task_deviations(trace.x, trace.sigma1_d, trace.sigma2_d, trace.team)  # (K+1, n), (K+1, N-1, n)
    kw = _line_kw(len(trace.t))
    fig = Figure(figsize=(9.5, 6), layout="constrained")
    a1, a2 = fig.subplots(2, 1, sharex=True)
    for c in range(dim):
        a1.plot(trace.t, s1[:, c], **kw, label=rf"$\tilde\sigma_1$ {_coord_name(c)}")
    a1.set_ylabel(r"$\tilde\sigma_1$ [m]")
    pairs, lines = n_agents - 1, (n_agents - 1) * dim
    title = "Fig. 4: task errors"
    if lines <= LEGEND_MAX_LINES:
        for j in range(pairs):
            for c in range(dim):
                a2.plot(trace.t, s2[:, j, c], lw=0.9, **kw, **_pair_style(pairs, dim, j, c),
                        label=rf"$\tilde\sigma_{{2,{j + 1}}}$ {_coord_name(c)}")
    elif lines:
        a2.plot(trace.t, s2.reshape(len(trace.t), -1), lw=0.6, **kw)
        a2.plot([], [], color="0.4", lw=0.6,
                label=rf"all {lines} components of $\tilde\sigma_2$" f"\n({pairs} pairs × {dim} coordinates)")
        title += rf" ($\tilde\sigma_2$: all {lines} components drawn)"
    a2.set_ylabel(r"$\tilde\sigma_2$ [m]" + "\n" + r"($\tilde\sigma_{2,j}$: error of $x_{j+1} - x_j$)")
    a2.set_xlabel("t [s]")
    shade_handles: list[Artist] = []
    for ax in (a1, a2):
        shade_handles = _shade(ax, trace, windows)
        ax.grid(True, alpha=0.3)
    legend_kw: dict[str, Any] = {"fontsize": 7, "loc": "upper left", "bbox_to_anchor": (1.01, 1.0)}
    h1, _ = a1.get_legend_handles_labels()
    if h1 or shade_handles:
        a1.legend(handles=h1 + shade_handles, **legend_kw)
    h2, _ = a2.get_legend_handles_labels()
    if h2:
        a2.legend(handles=h2, ncol=2 if len(h2) > 6 else 1, **legend_kw)
    fig.suptitle(title)
    return fig


def fig4_task_errors(trace: Trace, path: str | Path, *, windows: Sequence[Window] = (),
                     note: str | None = None) -> None:
    """Save :func:`build_fig4_task_errors` as PNG (``note``: see :func:`draw_all`)."""
    _save(build_fig4_task_errors(trace, windows=windows), path, note)


# --------------------------------------------------------------------------- errors
def build_error_norms(trace: Trace, tolerance: float | None = None, *,
                      windows: Sequence[Window] = (), recoveries: Sequence[float] = ()) -> Figure:
    """The three error series of summary.json, log scale, windows shaded; ``recoveries``: the times [s] at
    which the estimation error is back under the tolerance after a fault window (marked)."""
    fig = Figure(figsize=(9.5, 4), layout="constrained")
    ax = fig.subplots()
    kw = _line_kw(len(trace.t))
    for name, series in trace.errors.items():
        ax.semilogy(trace.t, np.maximum(series, 1e-16), **kw, label=name.replace("_", " "))
    if tolerance is not None:
        ax.axhline(tolerance, color="k", ls=":", lw=1, label="tolerance")
    shown = [t for t in recoveries if trace.t[0] <= t <= trace.t[-1]]
    if shown:
        level = tolerance if tolerance is not None else float(np.nanmin(trace.estimation_error))
        ax.plot(shown, [level] * len(shown), "^", color="k", ms=6, ls="none",
                label="recovered (estimation under the tolerance after a fault)")
    shade_handles = _shade(ax, trace, windows)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("[m]")
    handles, _ = ax.get_legend_handles_labels()
    ax.legend(handles=handles + shade_handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title("Error norms")
    return fig


def error_norms(trace: Trace, path: str | Path, tolerance: float | None = None, *,
                windows: Sequence[Window] = (), recoveries: Sequence[float] = (), note: str | None = None) -> None:
    """Save :func:`build_error_norms` as PNG (``note``: see :func:`draw_all`)."""
    _save(build_error_norms(trace, tolerance, windows=windows, recoveries=recoveries), path, note)


def draw_all(trace: Trace, out: str | Path, tolerance: float | None = None, *,
             windows: Sequence[Window] = (), recoveries: Sequence[float] = (), note: str | None = None) -> list[Path]:
    """Write every figure (:data:`FIGURES`) into ``out``; returns the paths.

    ``windows``: ``(start, end, label)`` tuples [s] shaded on Fig. 4 and the
    error norms; ``end`` may be past the trace's end or ``None`` (clipped).
    ``note``: a line every figure's title ends with (e.g. that the run was
    interrupted, and where).
    """
    out = Path(out)
    windows = list(windows)
    _normalize_windows(windows, -math.inf, math.inf)  # a bad window fails before any file is written
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / name for name in FIGURES]
    extra: dict[str, Any] = {"note": note} if note else {}
    fig2_estimates(trace, paths[0], **extra)
    # robot 1's estimates, or those of the first robot whose estimates are recorded (a record missing: all NaN)
    recorded = [i for i in range(trace.xhat.shape[1]) if not np.isnan(trace.xhat[:, i]).all()]
    fig3_paths(trace, paths[1], estimator=recorded[0] + 1 if recorded else 1, **extra)
    fig4_task_errors(trace, paths[2], windows=windows, **extra)
    error_norms(trace, paths[3], tolerance, windows=windows, recoveries=recoveries, **extra)
    return paths


# --------------------------------------------------------------------------- Fig. 5 (fault detection)
#: Fig. 5 draws every robot up to this many; beyond, the robots someone isolated (at most FIG5_MAX_PANELS).
FIG5_ALL_ROBOTS = 6
FIG5_MAX_PANELS = 8
#: The shade of Fig. 5's time before fault detection arms.
UNARMED_COLOUR = "0.88"
_EVENT_MARKERS = {"isolated": ("v", "k"), "excluded": ("X", "tab:red"), "compensating": ("P", "tab:green"),
                  "recovered": ("o", "tab:blue")}


def build_fig5_residuals(trace: Trace, params: Any, events: Sequence[Any] = (), *,
                         windows: Sequence[Window] = ()) -> Figure:
    """For each target robot, every observer's z of it over time (``agents.fdi``): the threshold at z = 1,
    fault windows shaded, each observer's isolations (and exclusions, compensations, recoveries) marked."""
    if trace.fdi_z is None:
        raise ValueError("the trace holds no fault-detection residuals (the run had no [fdi])")
    th, z = _estimates_z(trace, trace.fdi_z)
    n_agents = z.shape[1]
    isolated = sorted({e.target for e in events if e.event == "isolated"})
    if n_agents <= FIG5_ALL_ROBOTS:
        targets = list(range(1, n_agents + 1))
    elif isolated:
        targets = isolated[:FIG5_MAX_PANELS]
    else:  # nobody isolated: the robots whose residual came closest
        targets = (np.argsort(-np.nanmax(z, axis=(0, 1)))[:3] + 1).tolist()
    fig = Figure(figsize=(9.5, 1.7 * len(targets) + 1.0), layout="constrained")
    axes = np.atleast_1d(fig.subplots(len(targets), 1, sharex=True, squeeze=False)[:, 0])
    cmap = matplotlib.colormaps["tab10" if n_agents <= 10 else "tab20"]
    kw = _line_kw(len(th))
    shade_handles: list[Artist] = []
    # Before it arms the detector judges nobody: the observer's transient puts z above 1 there, harmlessly.
    arm_step = int(np.searchsorted(trace.t, params.arm_after - 1e-9))
    arm_t = float(trace.t[min(arm_step, len(trace.t) - 1)])
    unarmed = arm_t > float(trace.t[0])
    for ax, target in zip(axes, targets, strict=True):
        if unarmed:
            ax.axvspan(float(trace.t[0]), arm_t, color=UNARMED_COLOUR, lw=0, zorder=0, gid="unarmed")
        for i in range(n_agents):
            own = i == target - 1
            ax.plot(th, np.maximum(z[:, i, target - 1], 1e-3), color=cmap(i % cmap.N), lw=1.4 if own else 0.8,
                    ls="-" if own else "--", label=f"robot {i + 1}" + (" (own)" if own else ""), **kw)
        ax.axhline(1.0, color="k", lw=0.8, ls=":")
        for e in events:
            if e.target == target and e.event in _EVENT_MARKERS:
                marker, colour = _EVENT_MARKERS[e.event]
                ax.plot([trace.t[min(e.step, len(trace.t) - 1)]], [max(e.z, 1e-3)], marker, color=colour,
                        mec=cmap((e.observer - 1) % cmap.N), mew=1.2, ms=7, ls="none")
        ax.set_yscale("log")
        ax.set_ylabel(f"z of robot {target}")
        ax.grid(True, which="both", alpha=0.3)
        shade_handles = _shade(ax, trace, windows)
    axes[-1].set_xlabel("t [s]")
    handles, _ = axes[0].get_legend_handles_labels()
    marks = [Line2D([], [], ls="none", marker=m, color=c, label=name) for name, (m, c) in _EVENT_MARKERS.items()
             if any(e.event == name for e in events)]
    extra: list[Artist] = [Line2D([], [], color="k", lw=0.8, ls=":", label="threshold (z = 1)")]
    if unarmed:
        extra.append(Patch(facecolor=UNARMED_COLOUR, label=f"not armed (before {params.arm_after:g} s): "
                                                            "nobody isolated"))
        axes[0].text(float(trace.t[0]), 0.03, " not armed", transform=axes[0].get_xaxis_transform(), va="bottom",
                     ha="left", fontsize=8, color="0.3", gid="unarmed-label")
    axes[0].legend(handles=handles + extra + marks + shade_handles, fontsize=7, loc="upper left",
                   bbox_to_anchor=(1.01, 1.0))
    fig.suptitle(f"Fig. 5: fault-detection residuals, z = |filtered residual| / threshold "
                 f"(own {params.threshold_own:g}, others {params.threshold_other:g} m/s; "
                 f"armed after {params.arm_after:g} s; action {params.action})", fontsize=9)
    return fig


def _estimates_z(trace: Trace, fdi_z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The times and z of ``fdi_z`` (the trace's, known to be there)."""
    m = min(len(fdi_z), len(np.atleast_1d(trace.xhat_step)))
    steps = np.clip(np.asarray(np.atleast_1d(trace.xhat_step)[:m], dtype=np.int64), 0, len(trace.t) - 1)
    return trace.t[steps], fdi_z[:m]


def fig5_residuals(trace: Trace, path: str | Path, params: Any, events: Sequence[Any] = (), *,
                   windows: Sequence[Window] = (), note: str | None = None) -> Path:
    """Save :func:`build_fig5_residuals` as PNG; returns the path (``note``: see :func:`draw_all`)."""
    _save(build_fig5_residuals(trace, params, events, windows=windows), path, note)
    return Path(path)


# --------------------------------------------------------------------------- Fig. 6 (the blocklist)
#: Fig. 6's marks: an accusation (the accuser's colour) and a blocklisting.
_ACCUSE_MARKERS = {"accused": ("^", "tab:orange"), "blocklisted": ("X", "tab:red")}


def build_fig6_accusations(trace: Trace, scenario: Any, events: Sequence[Any] = (), *,
                           windows: Sequence[Window] = ()) -> Figure:
    """The blocklist (``[resilience]`` blocklist, ``agents.accuse``): top, who accused and who blocklisted whom
    over time (one row per accused robot; each mark at its step, edged in the colour of the robot that
    accused or blocklisted, an accusation labelled with its score z); below, every robot's estimation error
    ||^i xhat - x|| (the liars' dashed), the lies' windows shaded. The scores themselves are not in the trace:
    only the ones at the accusations (``resilience.jsonl``'s ``z``)."""
    n = int(trace.x.shape[1])
    liars = sorted({f.agent for f in getattr(scenario, "robot_faults", ()) if f.kind == "lie"})
    res = scenario.resilience
    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    fig = Figure(figsize=(9.5, 6.0), layout="constrained")
    ax_ev, ax_err = fig.subplots(2, 1, sharex=True, height_ratios=[1.0, 1.4])
    targets = sorted({e.target for e in events if e.event in _ACCUSE_MARKERS})
    row = {t: k for k, t in enumerate(targets)}
    t_end = len(trace.t) - 1
    for e in events:
        if e.event not in _ACCUSE_MARKERS:
            continue
        marker, colour = _ACCUSE_MARKERS[e.event]
        # the observers of one target side by side within its row, so that simultaneous marks stay apart
        y = row[e.target] + 0.6 * ((e.observer - 0.5) / n - 0.5)
        t = float(trace.t[min(e.step, t_end)])
        ax_ev.plot([t], [y], marker, color=colour, mec=cmap((e.observer - 1) % cmap.N), mew=1.5, ms=8, ls="none",
                   gid=f"{e.event}-{e.observer}-{e.target}")
        if e.event == "accused":
            ax_ev.annotate(f"{e.observer}: z {e.z:.1f}", (t, y), xytext=(4, 2), textcoords="offset points",
                           fontsize=6, color="0.3")
    ax_ev.set_yticks(range(len(targets)), [f"robot {t}" + (" (liar)" if t in liars else "") for t in targets])
    ax_ev.set_ylim(-0.6, max(len(targets), 1) - 0.4)
    if not targets:
        ax_ev.text(0.5, 0.5, "nobody accused", transform=ax_ev.transAxes, ha="center", va="center", color="0.4")
    ax_ev.set_ylabel("accused")
    ax_ev.grid(True, axis="x", alpha=0.3)
    shade_handles = _shade(ax_ev, trace, windows)
    _shade(ax_err, trace, windows, mark=False)
    m = min(len(trace.xhat), len(np.atleast_1d(trace.xhat_step)))
    steps = np.clip(np.asarray(np.atleast_1d(trace.xhat_step)[:m], dtype=np.int64), 0, t_end)
    th = trace.t[steps]
    err = np.linalg.norm(trace.xhat[:m] - trace.x[steps][:, None, :, :], axis=(2, 3))  # (m, N)
    kw = _line_kw(len(th))
    for i in range(n):
        liar = i + 1 in liars
        ax_err.plot(th, np.maximum(err[:, i], 1e-5), color=cmap(i % cmap.N), lw=0.8 if liar else 1.1,
                    ls="--" if liar else "-", label=f"robot {i + 1}" + (" (liar)" if liar else ""), **kw)
    for e in events:
        if e.event == "blocklisted":
            ax_err.axvline(float(trace.t[min(e.step, t_end)]), color="tab:red", lw=0.6, ls=":")
    ax_err.set_yscale("log")
    ax_err.set_ylabel("estimation error [m]")
    ax_err.set_xlabel("t [s]")
    ax_err.grid(True, which="both", alpha=0.3)
    marks = [Line2D([], [], ls="none", marker=mk, color=c, label=name) for name, (mk, c) in _ACCUSE_MARKERS.items()
             if any(e.event == name for e in events)]
    handles, _ = ax_err.get_legend_handles_labels()
    ax_ev.legend(handles=marks + shade_handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax_err.legend(handles=handles + [Line2D([], [], color="tab:red", lw=0.6, ls=":", label="a blocklisting")],
                  fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    n_acc = sum(e.event == "accused" for e in events)
    blocked = sorted({e.target for e in events if e.event == "blocklisted"})
    f = res.f if res is not None else 1
    fig.suptitle(f"Fig. 6: accusations and the blocklist (F = {f}): {n_acc} accusation{'s' if n_acc != 1 else ''}, "
                 f"blocklisted: {', '.join(map(str, blocked)) or 'nobody'}", fontsize=9)
    return fig


def fig6_accusations(trace: Trace, path: str | Path, scenario: Any, events: Sequence[Any] = (), *,
                     windows: Sequence[Window] = (), note: str | None = None) -> Path:
    """Save :func:`build_fig6_accusations` as PNG; returns the path (``note``: see :func:`draw_all`)."""
    _save(build_fig6_accusations(trace, scenario, events, windows=windows), path, note)
    return Path(path)
