"""How results look to people and scripts: one JSON shape and one readable table per frame."""

from __future__ import annotations

from typing import Any

from ringlocd.pipeline.types import FrameResult


def frame_json(index: int, result: FrameResult) -> dict[str, Any]:
    """The ``locate --format jsonl`` object for one frame."""
    d = result.as_dict()
    return {
        "index": index,
        "markers": d["markers"],
        "rejected": d["rejected"],
        "latency_ms": d["latency_ms"],
    }


def _v(v: tuple[float, float, float] | None, fmt: str) -> str:
    return "-" if v is None else "(" + ", ".join(format(c, fmt) for c in v) + ")"


def frame_table(index: int, result: FrameResult) -> str:
    """A readable block for one frame: a row per ring, then the rejections with their reasons."""
    lines = [
        f"frame {index}: {len(result.markers)} ring(s), {len(result.rejected)} rejected, "
        f"{result.latency_ms.get('total', 0.0):.1f} ms"
    ]
    if result.markers:
        lines.append(
            f"  {'#':>2}  {'entry point (mm)':<30}  {'normal':<24}  {'height':>6}  "
            f"{'icp rmse':>8}  {'r95 mm':>6}  method"
        )
    for i, m in enumerate(result.markers):
        q = m.quality
        height = q.get("height_mm")
        rmse = q.get("icp_rmse_mm")
        lines.append(
            f"  {i:>2}  {_v(m.entry_point_mm, '8.3f'):<30}  {_v(m.normal, '6.3f'):<24}  "
            f"{'-' if height is None else format(height, '6.2f'):>6}  "
            f"{'-' if rmse is None else format(rmse, '8.3f'):>8}  "
            f"{'-' if m.r95_mm is None else format(m.r95_mm, '6.3f'):>6}  {q.get('method')}"
        )
    for r in result.rejected:
        x, y, w, h = r.roi
        lines.append(f"  rejected at ({x}, {y}, {w}x{h}): {r.reason}")
    return "\n".join(lines)
