"""The figures: every one draws for any dimension and any trace length; legends, 3-D axes and windows."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from e2e_helpers import noiseless_doc
from matplotlib.figure import Figure
from matplotlib.image import imread
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from experiment.scenario import parse
from formation.results import figures
from formation.sim.simulator import Trace, simulate

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def make_trace(n_agents: int = 4, dim: int = 2, steps: int = 50, dt: float = 0.1,
               xhat_stride: int = 1, seed: int = 0) -> Trace:
    """A small consistent trace: robots converge onto a moving, non-circular ("offsets") formation."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps + 1) * dt
    offsets = rng.normal(size=(n_agents, dim))
    offsets -= offsets.mean(axis=0)
    sigma1_d = 0.5 + np.outer(t, np.linspace(0.2, -0.1, dim))
    p_d = sigma1_d[:, None, :] + offsets
    decay = np.exp(-t)[:, None, None]
    x = p_d + (rng.uniform(-2.0, 2.0, size=(n_agents, dim)) - p_d[0]) * decay
    xhat_full = x[:, None] + decay[..., None] * rng.normal(size=(n_agents, n_agents, dim))
    xhat_step = np.arange(0, steps + 1, xhat_stride)
    sigma2_d = np.diff(p_d, axis=1)
    return Trace(
        t=t, x=x, xhat=xhat_full[xhat_step], xhat_step=xhat_step,
        estimation_error=np.linalg.norm((xhat_full - x[:, None]).reshape(steps + 1, n_agents, -1),
                                        axis=2).max(axis=1),
        centroid_error=np.linalg.norm(sigma1_d - x.mean(axis=1), axis=1),
        formation_error=np.linalg.norm((sigma2_d - np.diff(x, axis=1)).reshape(steps + 1, -1), axis=1),
        sigma1_d=sigma1_d, sigma2_d=sigma2_d,
    )


def assert_png(path: Path) -> None:
    """A valid, non-trivial PNG: the magic bytes, > 10 kB, a real size, not one flat colour."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > 10_000, path
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200, path
    assert float(img[..., :3].std()) > 0.01, f"{path} is blank"


def assert_pngs(paths: list[Path]) -> None:
    assert [p.name for p in paths] == list(figures.FIGURES)
    for p in paths:
        assert_png(p)


def legend_texts(ax: Any) -> list[str]:
    legend = ax.get_legend()
    assert legend is not None
    return [t.get_text() for t in legend.get_texts()]


def window_patches(ax: Any) -> list[Any]:
    return [p for p in ax.patches if p.get_gid() == "window"]


def window_lines(ax: Any) -> list[Any]:
    return [ln for ln in ax.lines if ln.get_gid() == "window-line"]


WINDOWS = [(1.0, 2.0, "switch"), (3.0, 100.0, "fault drop [1, 2]"), (4.0, None, "switch"),
           (100.0, 200.0, "after the end")]


# ----------------------------------------------------------------------- every figure draws
def draw_one(name: str, trace: Trace, path: Path) -> Path:
    """Save the figure ``name`` (one of FIGURES) of ``trace`` as ``path``, with windows and a tolerance."""
    path.parent.mkdir(parents=True, exist_ok=True)
    draw = {
        "fig2_estimates.png": lambda: figures.fig2_estimates(trace, path),
        "fig3_paths.png": lambda: figures.fig3_paths(trace, path),
        "fig4_task_errors.png": lambda: figures.fig4_task_errors(trace, path, windows=WINDOWS),
        "errors.png": lambda: figures.error_norms(trace, path, 0.01, windows=WINDOWS),
    }[name]
    draw()
    return path


@pytest.mark.parametrize("name", figures.FIGURES)
@pytest.mark.parametrize("dim", [1, 2, 3, 5])
def test_every_figure_draws(tmp_path: Path, dim: int, name: str) -> None:
    trace = make_trace(n_agents=3 if dim != 2 else 4, dim=dim)
    assert_png(draw_one(name, trace, tmp_path / name))


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("name", figures.FIGURES)
@pytest.mark.parametrize("steps", [0, 1])
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_short_trace_draws(tmp_path: Path, steps: int, dim: int, name: str) -> None:
    """A run cut short after 1 or 2 points: every figure draws, nothing raises or warns."""
    trace = make_trace(n_agents=3, dim=dim, steps=steps)
    assert_png(draw_one(name, trace, tmp_path / name))


@pytest.mark.filterwarnings("error")
def test_draw_all_short_trace_with_windows(tmp_path: Path) -> None:
    trace = make_trace(n_agents=3, dim=1, steps=1)
    assert_pngs(figures.draw_all(trace, tmp_path, 0.01, windows=[(0.0, 5.0, "switch"), (0.05, 1.0, "fault")]))


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("name", figures.FIGURES)
@pytest.mark.parametrize("stride", [7, 100])
def test_decimated_xhat_draws(tmp_path: Path, stride: int, name: str) -> None:
    """xhat holds every 7th step, or only the first one."""
    trace = make_trace(n_agents=3, dim=2, xhat_stride=stride)
    assert len(trace.xhat) < len(trace.t)
    assert_png(draw_one(name, trace, tmp_path / name))


def test_decimated_estimates_are_drawn_at_their_times() -> None:
    trace = make_trace(n_agents=3, dim=2, xhat_stride=7)
    ax = figures.build_fig2_estimates(trace).axes[0]
    np.testing.assert_array_equal(ax.lines[0].get_xdata(), trace.t[trace.xhat_step])


@pytest.mark.parametrize("name", figures.FIGURES)
@pytest.mark.parametrize("dim", [1, 3])
def test_simulated_offsets_scenario_draws(tmp_path: Path, dim: int, name: str) -> None:
    """A real simulation (1 s, 4 robots on a ring) of an arbitrary "offsets" formation in 1-D and 3-D."""
    rows = [[0.0, 0.0, 0.0], [1.0, 0.2, 0.1], [0.3, 1.1, -0.2], [-0.4, 0.5, 0.6]]
    doc = noiseless_doc(
        dim=dim, duration=1.0,
        centroid={"kind": "static", "point": [1.0] * dim},
        formation={"kind": "offsets", "offsets": [r[:dim] for r in rows]},
        initial={"positions": [[float(i)] * dim for i in range(4)]},
    )
    del doc["world"]
    trace = simulate(parse(doc))
    assert trace.x.shape[2] == dim
    assert_png(draw_one(name, trace, tmp_path / name))


# --------------------------------------------------------------------------------- Fig. 3
def test_fig3_plane_keeps_the_2d_look() -> None:
    fig = figures.build_fig3_paths(make_trace(dim=2))
    left, right = fig.axes
    assert left.name == right.name == "rectilinear"
    assert right.get_xlabel() == "x [m]" and right.get_ylabel() == "y [m]"
    assert "Real paths (dotted)" in right.get_title()


@pytest.mark.parametrize("dim", [3, 5])
def test_fig3_uses_3d_axes(dim: int) -> None:
    fig = figures.build_fig3_paths(make_trace(n_agents=3, dim=dim))
    left, right = fig.axes
    assert left.name == right.name == "3d"
    assert right.get_zlabel() == "z [m]"
    for ax in (left, right):
        assert ("projection" in ax.get_title()) == (dim > 3)


def test_fig3_1d_is_against_time() -> None:
    trace = make_trace(dim=1)
    left, right = figures.build_fig3_paths(trace).axes
    for ax in (left, right):
        assert ax.get_xlabel() == "t [s]"
    # the true path of robot 1 is drawn against t
    assert np.array_equal(right.lines[0].get_xdata(), trace.t)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_fig3_legends(dim: int) -> None:
    fig = figures.build_fig3_paths(make_trace(n_agents=4, dim=dim))
    left, right = fig.axes
    texts = legend_texts(right)
    assert texts.count("start") == 1 and texts.count("end") == 1
    assert [s for s in texts if s.startswith("robot")] == [f"robot {j}" for j in range(1, 5)]
    assert "estimated by robot 1" in texts and "true path" in texts
    left_texts = legend_texts(left)
    assert "desired centroid" in left_texts
    assert sum(s.startswith("t = ") for s in left_texts) == 3


@pytest.mark.parametrize("dim", [2, 3])
def test_fig3_desired_formation_is_not_joined_in_id_order(dim: int) -> None:
    """Markers at each desired position, labelled with the robot id, spokes from the desired centroid."""
    trace = make_trace(n_agents=4, dim=dim)
    left = figures.build_fig3_paths(trace).axes[0]
    des = figures._desired_positions(trace)
    markers = [ln for ln in left.lines if ln.get_label() == "t = 0.0 s"]
    assert len(markers) == 1
    assert markers[0].get_linestyle() == "None"
    np.testing.assert_allclose(markers[0].get_xdata(), des[0, :, 0])
    np.testing.assert_allclose(markers[0].get_ydata(), des[0, :, 1])
    ids = [t.get_text().strip() for t in left.texts]
    assert sorted(ids) == sorted([str(i) for i in range(1, 5)] * 3)
    # a spoke polyline starts at the desired centroid of the first snapshot
    spokes = [ln for ln in left.lines if np.isnan(np.asarray(ln.get_xdata(), dtype=float)).any()]
    assert spokes
    assert np.isclose(spokes[0].get_xdata()[0], trace.sigma1_d[0, 0])


def test_fig3_bad_estimator() -> None:
    with pytest.raises(ValueError, match="estimator"):
        figures.build_fig3_paths(make_trace(n_agents=3), estimator=4)


# --------------------------------------------------------------------------------- Fig. 4
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_fig4_legend_labels_every_component(dim: int) -> None:
    fig = figures.build_fig4_task_errors(make_trace(n_agents=4, dim=dim), windows=WINDOWS)
    a1, a2 = fig.axes[:2]
    coords = "xyz"[:dim]
    assert legend_texts(a1) == ([rf"$\tilde\sigma_1$ {c}" for c in coords] + ["switch", "fault drop [1, 2]"])
    assert legend_texts(a2) == [rf"$\tilde\sigma_{{2,{j}}}$ {c}" for j in (1, 2, 3) for c in coords]
    assert len([ln for ln in a2.lines if ln.get_gid() != "window-line"]) == 3 * dim


def test_fig4_many_components_are_counted() -> None:
    fig = figures.build_fig4_task_errors(make_trace(n_agents=8, dim=2, steps=10))
    a2 = fig.axes[1]
    texts = legend_texts(a2)
    assert len(texts) == 1 and "all 14 components" in texts[0]
    assert "14" in fig.get_suptitle()
    assert len([ln for ln in a2.lines if len(ln.get_xdata())]) == 14


def test_fig4_is_shaded_on_both_axes() -> None:
    trace = make_trace(steps=50, dt=0.1)
    fig = figures.build_fig4_task_errors(trace, windows=WINDOWS)
    for ax in fig.axes[:2]:
        assert len(window_patches(ax)) == 3
        assert len(window_lines(ax)) == 2


# -------------------------------------------------------------------------------- windows
def test_error_norms_windows_shaded_and_clipped() -> None:
    trace = make_trace(steps=50, dt=0.1)  # t_K = 5 s
    fig = figures.build_error_norms(trace, 0.01, windows=WINDOWS)
    ax = fig.axes[0]
    patches = window_patches(ax)
    assert len(patches) == 3  # the window after the end is not drawn
    t_end = trace.t[-1]
    spans = sorted((p.get_x(), p.get_x() + p.get_width()) for p in patches)
    np.testing.assert_allclose(spans, [(1.0, 2.0), (3.0, t_end), (4.0, t_end)])
    assert ax.get_xlim()[1] < t_end + 0.1 * (t_end - trace.t[0])
    # one colour per distinct label
    colours = {p.get_x(): p.get_facecolor() for p in patches}
    assert colours[1.0] == colours[4.0] != colours[3.0]
    assert sorted(ln.get_xdata()[0] for ln in window_lines(ax)) == [1.0, 4.0]
    texts = legend_texts(ax)
    assert texts == ["estimation error", "centroid error", "formation error", "tolerance",
                     "switch", "fault drop [1, 2]"]


def test_error_norms_without_windows_or_tolerance() -> None:
    ax = figures.build_error_norms(make_trace()).axes[0]
    assert not window_patches(ax) and not window_lines(ax)
    assert legend_texts(ax) == ["estimation error", "centroid error", "formation error"]


def test_draw_all_is_backward_compatible(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``draw_all(trace, out, tolerance)`` still works; ``windows`` is keyword-only and reaches both figures."""
    calls: dict[str, tuple[Any, ...]] = {}

    def record(name: str) -> Callable[..., None]:
        def fake(trace: Trace, path: Path, *args: Any, **kwargs: Any) -> None:
            calls[name] = (path, args, kwargs)
        return fake

    for name in ("fig2_estimates", "fig3_paths", "fig4_task_errors", "error_norms"):
        monkeypatch.setattr(figures, name, record(name))
    trace = make_trace(steps=10)
    paths = figures.draw_all(trace, tmp_path / "new", 0.01)  # tolerance third and positional
    assert paths == [tmp_path / "new" / name for name in figures.FIGURES]
    assert calls["error_norms"] == (paths[3], (0.01,), {"windows": [], "recoveries": ()})
    figures.draw_all(trace, tmp_path, None, windows=tuple(WINDOWS), recoveries=[12.5])
    assert calls["error_norms"][2] == {"windows": WINDOWS, "recoveries": [12.5]}
    assert calls["fig4_task_errors"] == (tmp_path / "fig4_task_errors.png", (), {"windows": WINDOWS})
    with pytest.raises(TypeError):
        figures.draw_all(trace, tmp_path, 0.01, WINDOWS)  # type: ignore[misc]


@pytest.mark.parametrize("bad", [[(1.0, 2.0)], [(3.0, 2.0, "backwards")], [(float("nan"), 1.0, "nan")]])
def test_bad_windows_fail_before_any_file(tmp_path: Path, bad: list[Any]) -> None:
    with pytest.raises(ValueError, match="window"):
        figures.draw_all(make_trace(steps=5), tmp_path / "out", windows=bad)
    assert not (tmp_path / "out").exists()


def test_builders_return_figures() -> None:
    trace = make_trace(steps=5)
    for fig in (figures.build_fig2_estimates(trace), figures.build_fig3_paths(trace),
                figures.build_fig4_task_errors(trace), figures.build_error_norms(trace)):
        assert isinstance(fig, Figure)


def test_instant_windows_are_lines() -> None:
    """Switches given as instants ``(at, at, "switch")``: a vertical line each, a line in the legend."""
    trace = make_trace(steps=50, dt=0.1)
    windows = [(1.0, 1.0, "switch"), (2.5, 2.5, "switch"), (2.0, float("inf"), "link drop")]
    ax = figures.build_error_norms(trace, windows=windows).axes[0]
    assert sorted(ln.get_xdata()[0] for ln in window_lines(ax)) == [1.0, 2.5]
    assert [(p.get_x(), p.get_x() + p.get_width()) for p in window_patches(ax)] == [(2.0, trace.t[-1])]
    legend = ax.get_legend()
    handles = {t.get_text(): h for t, h in zip(legend.get_texts(), legend.legend_handles, strict=True)}
    assert isinstance(handles["switch"], Line2D)
    assert isinstance(handles["link drop"], Patch)


def test_the_results_module_names_every_figure_file() -> None:
    from formation.results.rundir import FIGURE_FILES

    assert tuple(FIGURE_FILES) == tuple(figures.FIGURES)


# ------------------------------------------------------------ fault windows: fixed colours, targets, notes
def png_title(path: Path) -> str:
    """The Title of a PNG's tEXt chunks (what _save writes), without an image library."""
    data, at = path.read_bytes(), 8
    while at < len(data):
        length, kind = int.from_bytes(data[at:at + 4], "big"), data[at + 4:at + 8]
        body = data[at + 8:at + 8 + length]
        if kind == b"tEXt" and body.startswith(b"Title\0"):
            return body[6:].decode("latin-1")
        at += 12 + length
    raise AssertionError(f"{path}: no Title")


def test_a_fault_kind_has_one_colour_in_every_run_and_the_legend_names_its_targets() -> None:
    trace = make_trace(steps=50, dt=0.1)
    one = [(1.0, 2.0, "link drop: 1-2"), (2.5, 3.0, "robot down: 3"), (3.5, 4.0, "link drop: 3-4")]
    other = [(0.5, 1.0, "robot down: 2"), (1.0, 1.5, "link loss: 2-3"), (2.0, 4.0, "link drop: 1-4")]
    colour = {}
    for windows in (one, other):
        ax = figures.build_error_norms(trace, windows=windows).axes[0]
        for p in window_patches(ax):
            kind = next(figures.window_kind(w[2])[0] for w in windows if w[0] == p.get_x())
            assert colour.setdefault(kind, tuple(p.get_facecolor()[:3])) == tuple(p.get_facecolor()[:3]), kind
    assert len(set(colour.values())) == len(colour) == 3
    legend = legend_texts(figures.build_error_norms(trace, windows=one).axes[0])
    assert legend[-2:] == ["link drop: 1-2, 3-4", "robot down: 3"], legend
    labels = [t.get_text().strip() for t in figures.build_fig4_task_errors(trace, windows=one).axes[0].texts
              if t.get_gid() == "window-label"]
    assert labels == ["1-2", "3", "3-4"], labels


def test_the_results_windows_name_their_link_or_robot() -> None:
    from formation.results.rundir import figure_windows

    sc = parse(noiseless_doc(faults=[{"link": [1, 2], "kind": "delay", "steps": 2, "start": 1.0, "end": 2.0}],
                             crashes=[{"agent": 3, "at": 2.0, "restart": 3.0}],
                             actuator_faults=[{"agent": 4, "kind": "stuck", "start": 0.5}]))
    assert sorted(w[2] for w in figure_windows(sc)) == ["actuator stuck: 4", "link delay: 1-2", "robot down: 3"]


def test_the_figures_of_an_interrupted_run_say_so_in_their_titles(tmp_path: Path) -> None:
    from formation.results.rundir import partial_note

    summary = {"partial": {"last_step": 300, "n_steps": 1200, "t": 15.0}}
    note = partial_note(summary, {"state": "interrupted"})
    assert note == "the run was interrupted at step 300 of 1200, t = 15.0 s: these figures end there"
    assert partial_note({}, None) is None and "failed at step 300" in partial_note(summary, {"state": "failed"})
    for path in figures.draw_all(make_trace(steps=20), tmp_path, 0.01, windows=WINDOWS[:2], note=note):
        assert note in png_title(path), path
    for path in figures.draw_all(make_trace(steps=20), tmp_path / "whole", 0.01):
        assert "interrupted" not in png_title(path)


@pytest.mark.filterwarnings("ignore::experiment.scenario.TopologyWarning")
def test_export_png_draws_the_instants_around_the_first_fault(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    from click.testing import CliRunner
    from e2e_helpers import write_scenario

    from formation.cli import main
    from formation.foxglove import export as foxglove

    doc = noiseless_doc(duration=5.0, faults=[{"link": [1, 2], "kind": "drop", "start": 2.0, "end": 3.0}],
                        crashes=[{"agent": 3, "at": 4.0}])
    scenario = write_scenario(tmp_path / "s.toml", doc)
    assert CliRunner().invoke(main, ["sim", str(scenario), "--out", str(tmp_path / "s"), "--no-figures"]).exit_code == 0
    drawn: dict[str, Any] = {}
    monkeypatch.setattr(foxglove, "draw_scene", lambda path, png, **kw: drawn.update(kw) or Path(png))
    r = CliRunner().invoke(main, ["export", str(tmp_path / "s"), "--png", str(tmp_path / "scene.png")])
    assert r.exit_code == 0, r.output
    assert drawn["times_s"] == [1.5, 2.5, 3.5], drawn
    assert drawn["captions"] == ["just before link drop 1-2", "during link drop 1-2", "just after link drop 1-2"]
    assert foxglove.fault_instants(parse(noiseless_doc(crashes=[{"agent": 2, "at": 4.0}]))) == (
        [3.5, 4.5, 5.0], ["just before robot 2 down", "during robot 2 down", "the end, robot 2 down still on"])
    assert foxglove.fault_instants(parse(noiseless_doc())) is None  # no fault: the start, middle and end
