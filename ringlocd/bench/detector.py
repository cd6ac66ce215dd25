"""``ringlocd bench detector``: the detector alone, on held-out simulated images.

The measurement is ``ringlocd.training.evaluate`` (shared with the training command, which
calibrates the threshold and writes the model card with it); this wraps it with ``detector.json``
and a plot.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ringlocd.training.evaluate import evaluate, text

__all__ = ["run", "text"]


def run(
    images: int = 400,
    model: str | Path | None = None,
    progress: bool = True,
    seed: int = 0,
    out_dir: Path | None = None,
    workers: int = 2,
) -> dict[str, Any]:
    """The learned and the classical detector on ``images`` held-out images; with ``out_dir``,
    ``detector.json`` (with every centre error) and ``detector.png`` there."""
    out, errors = evaluate(images, model, progress=progress, workers=workers, seed=seed)
    if out_dir is not None:
        from ringlocd.bench.plots import detector_plot

        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "detector.json").write_text(
            json.dumps(out | {"centre_errors_px": errors}, indent=1)
        )
        out["plots"] = detector_plot(out, errors, out_dir)
    return out
