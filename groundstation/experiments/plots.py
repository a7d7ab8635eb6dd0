"""Plots of the simulation study, mirroring the paper's Fig. 3 (PNG, labelled axes, units)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

LABELS = {
    "mpc": "MPC",
    "knode_mpc": "KNODE-MPC",
    "l1_mpc": "L1-MPC",
    "knode_mpc_online": "KNODE-MPC-Online",
    "l1_knode_mpc_direct": "L1-KNODE-MPC-Direct",
    "l1_knode_mpc_int": "L1-KNODE-MPC-Int",
}


def plot_fig3(rows: list[dict], out_dir: str | Path) -> list[Path]:
    """``fig3.png``: RMSE against speed, one panel per case × (shape, radius), one line per
    controller (seeded runs averaged); ``fig3_means.png``: mean RMSE per controller per case."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    if not rows:
        return []
    cases = sorted({r["case"] for r in rows})
    panels = sorted({(r["shape"], float(r["radius_m"])) for r in rows})
    controllers = [c for c in LABELS if any(r["controller"] == c for r in rows)]
    controllers += sorted({r["controller"] for r in rows} - set(controllers))

    def mean_at(ctrl, case, shape, radius, speed):
        vals = [
            float(r["rmse_m"])
            for r in rows
            if r["controller"] == ctrl
            and r["case"] == case
            and r["shape"] == shape
            and float(r["radius_m"]) == radius
            and float(r["speed_mps"]) == speed
        ]
        return float(np.mean(vals)) if vals else np.nan

    fig, axes = plt.subplots(
        len(cases), len(panels), figsize=(3.6 * len(panels), 2.8 * len(cases)), squeeze=False
    )
    for i, case in enumerate(cases):
        for j, (shape, radius) in enumerate(panels):
            ax = axes[i][j]
            speeds = sorted(
                {
                    float(r["speed_mps"])
                    for r in rows
                    if r["shape"] == shape and float(r["radius_m"]) == radius
                }
            )
            for ctrl in controllers:
                ys = [mean_at(ctrl, case, shape, radius, s) for s in speeds]
                ax.plot(speeds, ys, marker="o", ms=3, label=LABELS.get(ctrl, ctrl))
            ax.set_title(f"{case}: {shape}, r = {radius:g} m", fontsize=9)
            ax.set_xlabel("reference speed [m/s]")
            ax.set_ylabel("position RMSE [m]")
            ax.grid(True, alpha=0.3)
    # One legend for all panels, below them, so that no panel's lines are hidden.
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(controllers), fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    p1 = out / "fig3.png"
    fig.savefig(p1, dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9.5, 3.5))
    width = 0.8 / max(len(controllers), 1)
    x = np.arange(len(cases))
    for k, ctrl in enumerate(controllers):
        means = []
        for case in cases:
            pts = {
                (r["shape"], r["radius_m"], r["speed_mps"])
                for r in rows
                if r["controller"] == ctrl and r["case"] == case
            }
            vals = [mean_at(ctrl, case, s, float(rad), float(sp)) for s, rad, sp in pts]
            means.append(np.mean(vals) if vals else np.nan)
        ax.bar(x + k * width, means, width, label=LABELS.get(ctrl, ctrl))
    ax.set_xticks(x + width * (len(controllers) - 1) / 2, cases)
    ax.set_ylabel("mean position RMSE [m]")
    ax.set_title("Simulation study: mean RMSE over shapes, radii and speeds")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    p2 = out / "fig3_means.png"
    fig.savefig(p2, dpi=110)
    plt.close(fig)
    return [p1, p2]
