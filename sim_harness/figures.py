"""The seed's figures from merge reports: position trajectories and battery state of charge."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

COLORS = {"main": "tab:red", "secondary": "tab:blue"}


def plot_trajectories(reports: list[dict], out: Path) -> None:
    """Position vs time per car: reference dashed, measured as dots (seed Fig. "Comparison of
    vehicle trajectories"); one panel per controller, side by side."""
    fig, axes = plt.subplots(1, len(reports), figsize=(6.5 * len(reports), 4.5), squeeze=False, sharey=True)
    for ax, rep in zip(axes[0], reports, strict=True):
        L, S = rep["params"]["L"], rep["params"]["S"]
        for veh in rep["vehicles"]:
            c = COLORS[veh["road"]]
            ref, meas = veh["reference"], veh["measured"]
            if meas["t"]:
                ax.plot(meas["t"][::2], meas["p"][::2], ".", color=c, markersize=2)
            if ref["t"]:
                ax.plot(ref["t"], ref["p"], "--", color="k", linewidth=0.7, alpha=0.7)
        ax.axhspan(L, L + S, color="0.85", zorder=0, label="merging zone")
        done = rep["merge_completion_s"]
        title = f"{rep['controller']}: merge completed in {done:.1f} s" if done else f"{rep['controller']}"
        ax.set_title(title)
        ax.set_xlabel("time [s]")
        ax.set_ylim(-0.05, L + S + 0.1)
        ax.plot([], [], ".", color=COLORS["main"], label="main road (measured)")
        ax.plot([], [], ".", color=COLORS["secondary"], label="secondary road (measured)")
        ax.plot([], [], "--", color="k", label="reference")
    axes[0][0].set_ylabel("distance from control-zone entry [m]")
    axes[0][-1].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def plot_soc(reports: list[dict], out: Path) -> None:
    """State of charge over time per car, and final SOC per car (seed Figs. on SOC)."""
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    styles = ["-", ":"]
    for rep, style in zip(reports, styles, strict=False):
        for veh in rep["vehicles"]:
            axes[0].plot(veh["soc"]["t"], [100 * v for v in veh["soc"]["soc"]], style, color=COLORS[veh["road"]],
                         linewidth=0.8)
        axes[0].plot([], [], style, color="k", label=rep["controller"])
    axes[0].set_xlabel("time [s]")
    axes[0].set_ylabel("state of charge [%]")
    axes[0].legend()
    width = 0.8 / max(1, len(reports))
    for k, rep in enumerate(reports):
        ids = [v["id"] for v in rep["vehicles"]]
        final = [100 * v["final_soc"] for v in rep["vehicles"]]
        axes[1].bar([i + k * width for i in range(len(ids))], final, width, label=rep["controller"])
        axes[1].set_xticks([i + width * (len(reports) - 1) / 2 for i in range(len(ids))], ids, rotation=45)
    lo = min(100 * v["final_soc"] for rep in reports for v in rep["vehicles"])
    axes[1].set_ylim(max(0.0, lo - 0.5), 100.0)
    axes[1].set_ylabel("final state of charge [%]")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
