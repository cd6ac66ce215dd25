"""PNG plots for the benches, in the spirit of the paper's Figure 4 (matplotlib, optional)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)
FLOOR_MM = 1e-3


def _by(
    results: list[dict[str, Any]], group: str, key: str, method: str
) -> tuple[list[float], list[float], list[float], list[float]]:
    xs, means, p95s, devs = [], [], [], []
    for r in results:
        c = r["condition"]
        if c["group"] != group:
            continue
        o = r["methods"][method]
        errs = o["errors_mm"]
        if not errs:
            continue
        d = [t["mean_dev_mm"] for t in o["tracks"] if t["mean_dev_mm"] is not None]
        xs.append(float(c[key]))
        means.append(float(np.mean(errs)))
        p95s.append(float(np.percentile(errs, 95)))
        devs.append(float(np.mean(d)) if d else float("nan"))
    return xs, means, p95s, devs


def accuracy_plots(results: list[dict[str, Any]], out_dir: Path) -> list[str]:
    """Error and repeatability against distance and tilt; returns the files written."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed (pip install 'ringlocd[bench]'): no plots")
        return []
    written = []
    for group, key, label in (
        ("distance", "distance_mm", "working distance [mm]"),
        ("tilt", "tilt_deg", "tilt [deg]"),
    ):
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for method, style, colour in (
            ("refined", "o-", "tab:blue"),
            ("traditional", "s--", "tab:orange"),
        ):
            xs, means, p95s, devs = _by(results, group, key, method)
            axes[0].plot(xs, means, style, color=colour, label=f"{method} mean")
            axes[0].plot(xs, p95s, style, color=colour, alpha=0.45, label=f"{method} p95")
            # The baseline often answers the very same pixel every capture (deviation 0, as in
            # the paper's Table 1); a log axis cannot show 0, so such points sit at the floor.
            axes[1].plot(xs, np.maximum(devs, FLOOR_MM), style, color=colour, label=method)
        axes[0].set(
            xlabel=label,
            ylabel="entry-point error vs truth [mm]",
            yscale="log",
            title=f"Error against ground truth by {group}",
        )
        axes[1].set(
            xlabel=label,
            ylabel="mean deviation from mean [mm]",
            yscale="log",
            ylim=(FLOOR_MM * 0.8, None),
            title=f"Repeatability by {group} (0 drawn at {FLOOR_MM} mm)",
        )
        for ax in axes:
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
        fig.tight_layout()
        path = out_dir / f"accuracy_vs_{group}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(str(path))
    return written


def detector_plot(
    result: dict[str, Any], errors: dict[str, list[float]], out_dir: Path
) -> list[str]:
    """Recall against tilt and the box-centre error distribution, per detector."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed (pip install 'ringlocd[bench]'): no plots")
        return []
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, style in (("onnx", "o-"), ("classical", "s--")):
        if name not in result:
            continue
        bins = result[name]["recall_by_tilt_10deg"]
        axes[0].plot([b["tilt_deg"] for b in bins], [b["recall"] for b in bins], style, label=name)
        e = np.sort(errors.get(name, []))
        if len(e):
            axes[1].plot(e, np.arange(1, len(e) + 1) / len(e), style[1:], label=name)
    axes[0].axhline(0.995, color="grey", lw=0.8, ls=":")
    axes[0].set(xlabel="tilt from the line of sight [deg]", ylabel="recall", ylim=(0.9, 1.005))
    axes[1].axvline(1.5, color="grey", lw=0.8, ls=":")
    axes[1].set(xlabel="box-centre error [px, 1280x800]", ylabel="fraction of rings", xlim=(0, 8))
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"detector on {result['onnx']['images']} held-out simulated images")
    fig.tight_layout()
    path = out_dir / "detector.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [str(path)]


_HEAT_COLUMNS = (
    ("recall", "recall", ".3f"),
    ("false_positives", "false poses", "d"),
    ("err_p95_mm", "error p95 mm", ".2f"),
    ("mdm_near_mm", "MDM <=450 mm", ".3f"),
    ("mdm_far_mm", "MDM >450 mm", ".3f"),
    ("coverage", "r95 coverage", ".2f"),
)


def robustness_heatmap(matrix: dict[str, dict[str, Any]], out_dir: Path) -> list[str]:
    """One row per cell, one column per figure: green where it meets its target, red where not,
    grey where the cell has no such figure; each square carries its value."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed (pip install 'ringlocd[bench]'): no plots")
        return []
    names = list(matrix)
    colour = np.zeros((len(names), len(_HEAT_COLUMNS), 3))
    fig, ax = plt.subplots(figsize=(8.5, 0.24 * len(names) + 1.6))
    for i, name in enumerate(names):
        cell = matrix[name]
        for j, (key, _, fmt) in enumerate(_HEAT_COLUMNS):
            ok = cell["pass"][key]
            colour[i, j] = (
                (0.85, 0.85, 0.85)
                if ok is None
                else ((0.62, 0.85, 0.62) if ok else (0.95, 0.55, 0.5))
            )
            v = cell[key]
            ax.text(
                j, i, "-" if v is None else format(v, fmt), ha="center", va="center", fontsize=7
            )
    ax.imshow(colour, aspect="auto")
    ax.set_xticks(range(len(_HEAT_COLUMNS)), [c[1] for c in _HEAT_COLUMNS], fontsize=8)
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.xaxis.tick_top()
    ax.set_title("bench robustness: every variation axis, 300-600 mm, 0-45 deg", fontsize=9)
    fig.tight_layout()
    path = out_dir / "robustness.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [str(path)]
