"""The paper's figures from a trace, as PNG: Fig. 2, 3 and 4 (section VII)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from formation.sim import Trace  # noqa: E402

# Fig. 2 draws one row per robot; past this many robots only the first ones are drawn.
FIG2_MAX_ROBOTS = 10
FIGURES = ("fig2_estimates.png", "fig3_paths.png", "fig4_task_errors.png", "errors.png")


def fig2_estimates(trace: Trace, path: Path) -> None:
    """Every robot's estimate of every robot's position against the truth (Fig. 2)."""
    n_agents, dim = trace.x.shape[1], trace.x.shape[2]
    rows = min(n_agents, FIG2_MAX_ROBOTS)
    th = trace.t[trace.xhat_step]
    fig, axes = plt.subplots(rows, dim, figsize=(4.0 * dim, 1.6 * rows + 0.8), sharex=True,
                             squeeze=False)
    labels = "xyz"
    for j in range(rows):
        for c in range(dim):
            ax = axes[j, c]
            for k in range(n_agents):
                ax.plot(th, trace.xhat[:, k, j, c], lw=0.9,
                        label=f"robot {k + 1}" if (j == 0 and c == 0 and n_agents <= 10) else None)
            ax.plot(trace.t, trace.x[:, j, c], "k--", lw=1.2, label="true" if j == c == 0 else None)
            coord = labels[c] if c < 3 else f"q{c + 1}"
            ax.set_ylabel(f"{coord}$_{{{j + 1}}}$ [m]")
    for c in range(dim):
        axes[-1, c].set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=6, ncol=3, loc="best")
    fig.suptitle("Fig. 2: estimates $^k\\hat x_j$ of every robot k against the true $x_j$ (dashed)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig3_paths(trace: Trace, path: Path, estimator: int = 1) -> None:
    """Desired centroid and formation (left); real paths and one robot's estimated paths (right)."""
    x, n_agents = trace.x, trace.x.shape[1]
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 5))
    left.plot(trace.sigma1_d[:, 0], trace.sigma1_d[:, 1], "k-", lw=1, label="desired centroid")
    offsets = np.concatenate(
        [np.zeros((trace.sigma2_d.shape[0], 1, x.shape[2])), np.cumsum(trace.sigma2_d, axis=1)], axis=1)
    offsets -= offsets.mean(axis=1, keepdims=True)
    # Snapshots spread over the part of the run where the desired centroid moves.
    moving = np.nonzero(np.any(np.abs(trace.sigma1_d - trace.sigma1_d[-1]) > 1e-9, axis=1))[0]
    k_end = int(moving[-1]) + 1 if moving.size else len(trace.t) - 1
    for frac, colour in zip((0.0, 0.5, 1.0), ("tab:blue", "tab:orange", "tab:green"), strict=True):
        k = int(round(frac * k_end))
        pts = trace.sigma1_d[k] + offsets[k]
        ring = np.vstack([pts, pts[:1]])
        left.plot(ring[:, 0], ring[:, 1], "o-", color=colour, ms=4, label=f"t = {trace.t[k]:.1f} s")
    left.set_title("Desired centroid and formation")
    left.axis("equal")
    left.legend(fontsize=8)
    e = estimator - 1
    for j in range(n_agents):
        colour = f"C{j % 10}"
        right.plot(x[:, j, 0], x[:, j, 1], ":", color=colour, lw=1.4)
        right.plot(trace.xhat[:, e, j, 0], trace.xhat[:, e, j, 1], "-", color=colour, lw=0.9,
                   label=f"robot {j + 1}" if n_agents <= 10 else None)
        right.plot(x[0, j, 0], x[0, j, 1], "s", color=colour, ms=4)
    right.set_title(f"Real paths (dotted) and as estimated by robot {estimator} (solid)")
    right.axis("equal")
    if n_agents <= 10:
        right.legend(fontsize=7)
    for ax in (left, right):
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig4_task_errors(trace: Trace, path: Path) -> None:
    r"""Components of :math:`\tilde\sigma_1` and :math:`\tilde\sigma_2` over time (Fig. 4)."""
    s1 = trace.sigma1_d - trace.x.mean(axis=1)
    s2 = (trace.sigma2_d - np.diff(trace.x, axis=1)).reshape(len(trace.t), -1)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a1.plot(trace.t, s1)
    a1.set_ylabel(r"$\tilde\sigma_1$ [m]")
    a2.plot(trace.t, s2, lw=0.8)
    a2.set_ylabel(r"$\tilde\sigma_2$ [m]")
    a2.set_xlabel("t [s]")
    fig.suptitle("Fig. 4: task errors")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def error_norms(trace: Trace, path: Path, tolerance: float | None = None) -> None:
    """The three error series of summary.json, log scale."""
    fig, ax = plt.subplots(figsize=(8, 4))
    for name, series in trace.errors.items():
        ax.semilogy(trace.t, np.maximum(series, 1e-16), label=name.replace("_", " "))
    if tolerance is not None:
        ax.axhline(tolerance, color="k", ls=":", lw=1, label="tolerance")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("[m]")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def draw_all(trace: Trace, out: str | Path, tolerance: float | None = None) -> list[Path]:
    """Write every figure into ``out``; returns the paths."""
    out = Path(out)
    paths = [out / name for name in FIGURES]
    fig2_estimates(trace, paths[0])
    fig3_paths(trace, paths[1])
    fig4_task_errors(trace, paths[2])
    error_norms(trace, paths[3], tolerance)
    return paths
