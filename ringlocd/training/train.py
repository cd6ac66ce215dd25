"""``ringlocd train-detector``: render the data, train RingNet, export ONNX, write the model card.

Reproducible: every draw comes from generators seeded by ``--seed``, torch runs deterministic
kernels on a fixed number of threads, and the data are rendered in index order, so the same
command on the same machine gives the same weights.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx  # imported here, not at export: a missing onnx must stop the command before training
import torch
from torch.nn import functional as F

from ringlocd.pipeline.learned import (
    CHANNELS,
    HEAT,
    INPUT_NAME,
    INPUT_SIZE,
    OUTPUT_NAME,
    STRIDE,
    THRESHOLD_KEY,
    OnnxDetector,
)
from ringlocd.progress import Progress
from ringlocd.training import scenes
from ringlocd.training.augment import AUGMENTATION, make_crop
from ringlocd.training.net import WIDTHS, Exported, RingNet
from ringlocd.training.targets import encode

OPSET = 17
# The score threshold is set so that this share of the validation rings is proposed: a missed
# ring is a lost pose, while a look-alike proposed by mistake costs one 3D check and a rejection.
CALIBRATION_RECALL = 0.998
THRESHOLD_LIMITS = (0.1, 0.5)
CALIBRATION_FLOOR = 0.05  # the threshold the calibration itself decodes with
DEFAULT_THRESHOLD = 0.35  # for runs without calibration images (tiny test runs)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides the trained weights (it goes into the model card)."""

    images: int = 2000
    epochs: int = 40
    seed: int = 0
    batch: int = 32
    crop: int = 256  # training crops, in detection-image pixels (the net is fully convolutional)
    lr: float = 3e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    threads: int = 2
    workers: int = 2  # processes rendering the training images
    extra_takes: tuple[str, ...] = field(default_factory=tuple)
    eval_images: int = 300  # held-out images measured after training (0: none)
    calibration_images: int = 200  # validation images the score threshold is chosen on

    def steps_per_epoch(self, images: int) -> int:
        """One epoch shows each of ``images`` (the rendered ones and those of the extra takes)
        once as original and once as enhanced copy."""
        return max(1, math.ceil(2 * images / self.batch))


def focal_loss(logits: torch.Tensor, heat: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, normalised by the number of ring centres."""
    p = torch.sigmoid(logits)
    pos = (heat >= 1.0).float()
    log_p = F.logsigmoid(logits)
    log_q = F.logsigmoid(-logits)
    pos_term = pos * (1 - p) ** 2 * log_p
    neg_term = (1 - pos) * (1 - heat) ** 4 * p**2 * log_q
    return -((pos_term + neg_term) * weight).sum() / pos.sum().clamp(min=1.0)


def losses(out: torch.Tensor, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Heatmap, offset and size losses for one batch."""
    heat = focal_loss(out[:, HEAT], batch["heat"], batch["weight"])
    mask = batch["reg_mask"].unsqueeze(1)
    n = mask.sum().clamp(min=1.0)
    reg = (out[:, HEAT + 1 :] - batch["reg"]).abs() * mask
    offset = reg[:, :2].sum() / n
    size = reg[:, 2:].sum() / n
    return {"heat": heat, "offset": offset, "size": size, "total": heat + offset + 0.5 * size}


class Batches:
    """Training batches: each epoch walks every (image, original-or-enhanced) pair once."""

    def __init__(self, samples: list[scenes.Sample], cfg: TrainConfig) -> None:
        self.samples = samples
        self.cfg = cfg
        self.rng = np.random.default_rng([cfg.seed, 7])
        self._order: list[int] = []

    def _next_pair(self) -> int:
        if not self._order:
            self._order = list(self.rng.permutation(2 * len(self.samples)))
        return int(self._order.pop())

    def __call__(self) -> dict[str, torch.Tensor]:
        images, maps = [], []
        n = len(self.samples)
        for _ in range(self.cfg.batch):
            first = self._next_pair()
            picks = [first % n, *(int(k) for k in self.rng.integers(0, n, 3))]
            enhanced = [first >= n, *(bool(e) for e in self.rng.random(3) < 0.5)]
            crop = make_crop([self.samples[k] for k in picks], enhanced, self.cfg.crop, self.rng)
            images.append(crop.image)
            maps.append(encode(crop.boxes, crop.ignore, self.cfg.crop, crop.lookalikes))
        x = torch.from_numpy(np.stack(images)).float().unsqueeze(1).expand(-1, CHANNELS, -1, -1)
        return {
            "image": x.contiguous(),
            "heat": torch.from_numpy(np.stack([m.heat for m in maps])),
            "weight": torch.from_numpy(np.stack([m.weight for m in maps])),
            "reg": torch.from_numpy(np.stack([m.reg for m in maps])),
            "reg_mask": torch.from_numpy(np.stack([m.reg_mask for m in maps])),
        }


def _learning_rate(cfg: TrainConfig, step: int, total: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, total - cfg.warmup_steps)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * t))


def load_data(cfg: TrainConfig, progress: bool) -> list[scenes.Sample]:
    """Render the training images and read the extra (hard-case) takes."""
    bar = Progress(cfg.images, "render", enabled=progress)
    samples = list(bar.iterate(scenes.simulated("train", cfg.seed, cfg.images, cfg.workers)))
    for take in cfg.extra_takes:
        samples += list(scenes.from_take(take))
    return samples


def fit(
    samples: list[scenes.Sample], cfg: TrainConfig, progress: bool
) -> tuple[RingNet, list[dict[str, float]]]:
    """Train a RingNet on ``samples``; returns it (in eval mode) and the loss history."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    torch.use_deterministic_algorithms(True)
    net = RingNet()
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    batches = Batches(samples, cfg)
    per_epoch = cfg.steps_per_epoch(len(samples))
    total = cfg.epochs * per_epoch
    history: list[dict[str, float]] = []
    running: dict[str, float] = {}
    bar = Progress(total, "train", enabled=progress)
    net.train()
    for step in range(total):
        for group in opt.param_groups:
            group["lr"] = _learning_rate(cfg, step, total)
        batch = batches()
        parts = losses(net(batch["image"]), batch)
        opt.zero_grad(set_to_none=True)
        parts["total"].backward()
        opt.step()
        for k, v in parts.items():
            running[k] = running.get(k, 0.0) + float(v.detach())
        if (step + 1) % per_epoch == 0 or step + 1 == total:
            seen = (step % per_epoch) + 1
            history.append({"step": step + 1, **{n: v / seen for n, v in running.items()}})
            running = {}
        bar.update()
    return net.eval(), history


def export(net: RingNet, out: Path, metadata: dict[str, str]) -> None:
    """Write the ONNX file: fixed 640x400 input, any batch size, opset OPSET, with metadata."""
    w, h = INPUT_SIZE
    out.parent.mkdir(parents=True, exist_ok=True)
    model = Exported(net).eval()
    dummy = torch.zeros(1, CHANNELS, h, w)
    tmp = out.with_suffix(".tmp.onnx")
    # The TorchScript exporter (dynamo=False), not the torch.export one: that one needs
    # onnxscript, and this plain convolutional net needs nothing it adds. torch warns that the
    # TorchScript exporter is deprecated; the warning is silenced here, where the choice is made.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model,
            (dummy,),
            str(tmp),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )
    proto = onnx.load(str(tmp))
    onnx.checker.check_model(proto)
    _set_metadata(proto, metadata)
    proto.producer_name = "ringlocd train-detector"
    onnx.save(proto, str(out))
    tmp.unlink()


def card_path(out: Path) -> Path:
    """The model card beside the model: ring_detector.onnx -> ring_detector.card.json/.md."""
    return out.with_suffix(".card.json")


def run(
    cfg: TrainConfig,
    out: Path,
    progress: bool = True,
    on_phase: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """The whole command: data, training, export, held-out evaluation, model card."""
    t0 = time.monotonic()
    on_phase(f"rendering {cfg.images} training images ({cfg.workers} processes)")
    samples = load_data(cfg, progress)
    t_data = time.monotonic() - t0
    rings = int(sum(len(s.outlines) for s in samples))
    on_phase(
        f"training {cfg.epochs} epochs of {cfg.steps_per_epoch(len(samples))} steps on "
        f"{len(samples)} "
        f"images ({rings} rings)"
    )
    net, history = fit(samples, cfg, progress)
    t_train = time.monotonic() - t0 - t_data
    w, h = INPUT_SIZE
    meta = {
        "ringlocd.input": f"{INPUT_NAME}: float32 [N, {CHANNELS}, {h}, {w}], gray 0..255 "
        "repeated in 3 channels",
        "ringlocd.output": f"{OUTPUT_NAME}: [N, 5, {h // STRIDE}, {w // STRIDE}] heat, "
        "offset x, offset y, log w, log h (stride 4)",
        "ringlocd.train_config": json.dumps(asdict(cfg), sort_keys=True),
    }
    # The model is written beside ``out`` and moved over it only once it carries its threshold,
    # so an interrupted run never leaves a shipped model that cannot load.
    staging = out.with_suffix(".staging.onnx")
    export(net, staging, meta)
    card: dict[str, Any] = {
        "model": out.name,
        "architecture": f"RingNet (ringlocd/training/net.py), widths {list(WIDTHS)}, "
        f"{sum(p.numel() for p in net.parameters())} parameters, CenterNet-style stride-4 head",
        "input": meta["ringlocd.input"],
        "output": meta["ringlocd.output"],
        "opset": OPSET,
        "train_config": asdict(cfg),
        "data": {
            "images": len(samples),
            "rings": rings,
            "recipe": scenes.RECIPE,
            "augmentation": AUGMENTATION,
            "stream": "train (calibration: validation; the detector bench: heldout)",
        },
        "loss_history": history,
        "seconds": {"data": round(t_data, 1), "train": round(t_train, 1)},
        "torch": torch.__version__,
    }
    card = finish(staging, out, cfg, card, progress, on_phase)
    card["seconds"]["total"] = round(time.monotonic() - t0, 1)
    write_card(out, card)
    return card


def calibrate(out: Path, cfg: TrainConfig, progress: bool) -> dict[str, Any]:
    """Choose the score threshold on validation images (never the held-out ones)."""
    n = cfg.calibration_images
    if not n:
        return {"threshold": DEFAULT_THRESHOLD, "images": 0, "note": "not calibrated"}
    from ringlocd.training.evaluate import ring_scores

    bar = Progress(n, "render validation images", enabled=progress)
    samples = list(bar.iterate(scenes.simulated("validation", cfg.seed, n, cfg.workers)))
    scores = ring_scores(OnnxDetector(out, threshold=CALIBRATION_FLOOR), samples)
    if not len(scores):
        return {"threshold": DEFAULT_THRESHOLD, "images": n, "note": "no rings to calibrate on"}
    chosen = float(np.quantile(scores, 1 - CALIBRATION_RECALL, method="lower"))
    threshold = float(np.clip(chosen, *THRESHOLD_LIMITS))
    return {
        "threshold": round(threshold, 4),
        "images": n,
        "rings": len(scores),
        "target_recall": CALIBRATION_RECALL,
        "recall_at_threshold": round(float(np.mean(scores >= round(threshold, 4))), 5),
    }


def set_threshold(out: Path, threshold: float) -> None:
    """Write the score threshold into the model's metadata (replacing any earlier one)."""
    proto = onnx.load(str(out))
    _set_metadata(proto, {THRESHOLD_KEY: repr(threshold)})
    onnx.save(proto, str(out))


def _set_metadata(proto: Any, items: dict[str, str]) -> None:
    """Set ``items`` in an ONNX model's metadata, replacing entries with the same keys."""
    kept = [p for p in proto.metadata_props if p.key not in items]
    del proto.metadata_props[:]
    proto.metadata_props.extend(kept)
    for k, v in sorted(items.items()):
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v


def finish(
    staging: Path,
    out: Path,
    cfg: TrainConfig,
    card: dict[str, Any],
    progress: bool,
    on_phase: Callable[[str], None],
) -> dict[str, Any]:
    """After export to ``staging``: calibrate the threshold into the model, move it to ``out``,
    then measure it on held-out images."""
    on_phase(f"calibrating the score threshold on {cfg.calibration_images} validation images")
    card["calibration"] = calibrate(staging, cfg, progress)
    set_threshold(staging, card["calibration"]["threshold"])
    card["score_threshold"] = card["calibration"]["threshold"]
    os.replace(staging, out)
    if cfg.eval_images:
        from ringlocd.training.evaluate import evaluate

        on_phase(f"measuring on {cfg.eval_images} held-out images")
        card["heldout"], _ = evaluate(
            cfg.eval_images, model=out, progress=progress, workers=cfg.workers, compare=False
        )
    return card


def write_card(out: Path, card: dict[str, Any]) -> None:
    """The model card: JSON for tools and the same facts as Markdown for people."""
    card_path(out).write_text(json.dumps(card, indent=1, sort_keys=True) + "\n")
    out.with_suffix(".card.md").write_text(card_markdown(card))


def card_markdown(card: dict[str, Any]) -> str:
    """The model card as Markdown (generated; edit the training code, not this file)."""
    cfg = card["train_config"]
    lines = [
        f"# Model card: {card['model']}",
        "",
        "Generated by `ringlocd train-detector`; the same facts are in the `.card.json` beside it.",
        "",
        f"- **Architecture:** {card['architecture']}",
        f"- **Input:** {card['input']}",
        f"- **Output:** {card['output']}",
        f"- **Opset:** {card['opset']}; decoded in numpy (`ringlocd/pipeline/learned.py`), "
        f"score threshold {card['score_threshold']} ({_calibration_text(card['calibration'])})",
        f"- **Training:** `ringlocd train-detector --images {cfg['images']} --epochs "
        f"{cfg['epochs']} --seed {cfg['seed']}`, batch {cfg['batch']}, crops {cfg['crop']} px, "
        f"AdamW lr {cfg['lr']} (cosine), {cfg['threads']} threads, torch {card['torch']}",
        f"- **Data:** {card['data']['images']} simulated images, {card['data']['rings']} rings. "
        f"{card['data']['recipe']}",
        f"- **Augmentation:** {card['data']['augmentation']}",
        f"- **Extra takes:** {', '.join(cfg['extra_takes']) or 'none'}",
        *([f"- **Provenance:** {card['provenance']}"] if "provenance" in card else []),
        "- **Time:** "
        + ", ".join(f"{k} {v:.0f} s" for k, v in card["seconds"].items())
        + " on this machine's CPU",
        "",
    ]
    if "heldout" in card:
        from ringlocd.training.evaluate import text

        lines += ["## Held-out simulated set", "", "```", text(card["heldout"]), "```", ""]
    last = card["loss_history"][-1] if card["loss_history"] else {}
    lines += [f"Final epoch loss: {json.dumps({k: round(v, 4) for k, v in last.items()})}", ""]
    return "\n".join(lines)


def _calibration_text(cal: dict[str, Any]) -> str:
    if "rings" not in cal:
        return str(cal.get("note", "not calibrated"))
    return (
        f"calibrated on {cal['images']} validation images, {cal['rings']} rings: "
        f"{cal['recall_at_threshold']:.2%} of them at or above it, "
        f"target {cal['target_recall']:.1%}"
    )
