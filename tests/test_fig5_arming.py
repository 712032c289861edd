"""Fig. 5 marks the time before fault detection arms (issue 29, item 7): z above 1 there isolates nobody."""

from __future__ import annotations

import numpy as np
import pytest

from experiment.scenario import load
from formation.results.figures import build_fig5_residuals
from formation.sim.simulator import simulate_fdi

pytestmark = pytest.mark.timeout(120)


def test_fig5_shades_and_labels_the_unarmed_time() -> None:
    sc = load("paper")
    trace, fdi = simulate_fdi(sc)
    fig = build_fig5_residuals(trace, sc.fdi, fdi.events)
    arm_t = np.ceil(sc.fdi.arm_after / sc.dt - 1e-9) * sc.dt  # the first step the detector judges
    panels = [ax for ax in fig.axes if ax.get_ylabel().startswith("z of robot")]
    assert len(panels) == sc.n_agents
    for ax in panels:
        spans = [p for p in ax.patches if p.get_gid() == "unarmed"]
        assert len(spans) == 1, ax.get_ylabel()
        x0, x1 = spans[0].get_x(), spans[0].get_x() + spans[0].get_width()
        assert x0 == pytest.approx(float(trace.t[0])) and x1 == pytest.approx(arm_t), (x0, x1)
    labels = [t.get_text() for t in panels[0].get_legend().get_texts()]
    assert any("not armed" in text and f"{sc.fdi.arm_after:g} s" in text for text in labels), labels
    assert any(t.get_text().strip().startswith("not armed") for t in panels[0].texts), "no label on the span"
