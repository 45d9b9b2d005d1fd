"""Evaluate a model on a batch of cycles and write the report as JSON and Markdown.

Two target sets, each channel evaluated with `hpinn.evaluate.metrics.channel_metrics`:

* ``"noisy"``: the motor forces as recorded in the dataset (for synthetic data: the noisy
  targets, as the paper's Tables 1–2; for field data: the measurements).
* ``"clean"``: the noise-free motor forces (``hoist_force_clean``/``crowd_force_clean``), only
  for synthetic data that carries them.

The latent channels (F_t, F_n, m_t) are never noisy (conventions §4), so they are evaluated against
their single truth and appear identically in both sets. A channel is reported only when the
model predicts it and the data has its truth.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from hpinn.evaluate.metrics import ChannelMetrics, channel_metrics
from hpinn.inference import model_forward
from hpinn.names import OUTPUT_NAMES
from hpinn.types import LoadPrediction, SequenceBatch

__all__ = [
    "CHANNELS",
    "EvaluationReport",
    "evaluate_model",
    "evaluate_prediction",
    "predict_batch",
    "write_report",
]

CHANNELS: dict[str, tuple[str, str]] = {
    "hoist_force": ("hoist force F_r", "N"),
    "crowd_force": ("crowd force F_h", "N"),
    "tangential_resistance": ("tangential resistance F_t", "N"),
    "normal_resistance": ("normal resistance F_n", "N"),
    "loaded_mass": ("loaded mass m_t", "kg"),
}
"""Channel -> (label, unit), in report order."""


@dataclass(frozen=True)
class EvaluationReport:
    """Metrics of one model on one set of cycles.

    Attributes:
        cycles: number of cycles evaluated.
        metrics: target set (``"noisy"``, ``"clean"``) -> channel -> `ChannelMetrics`.
        info: free descriptive fields (model kind, checkpoint, dataset, split, ...).
    """

    cycles: int
    metrics: dict[str, dict[str, ChannelMetrics]]
    info: dict[str, Any] = field(default_factory=dict)

    def get(self, channel: str, target: str = "noisy") -> ChannelMetrics | None:
        """The metrics of ``channel`` against ``target``, or None when not evaluated."""
        return self.metrics.get(target, {}).get(channel)

    def to_dict(self) -> dict[str, Any]:
        return {
            "cycles": self.cycles,
            "info": self.info,
            "metrics": {
                target: {ch: m.to_dict() for ch, m in chans.items()}
                for target, chans in self.metrics.items()
            },
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EvaluationReport:
        return cls(
            cycles=int(d["cycles"]),
            info=dict(d.get("info", {})),
            metrics={
                target: {ch: ChannelMetrics.from_dict(m) for ch, m in chans.items()}
                for target, chans in d["metrics"].items()
            },
        )

    def to_markdown(self, title: str = "Evaluation") -> str:
        """A Markdown section: one table per target set, one row per channel."""
        lines = [f"## {title}", ""]
        for key, value in self.info.items():
            lines.append(f"- {key}: {value}")
        lines += [f"- cycles: {self.cycles}", ""]
        for target, chans in self.metrics.items():
            lines += [
                f"### Against the {target} targets",
                "",
                "| channel | unit | R² (mean per cycle) | MAE | RMSE |",
                "|---|---|---:|---:|---:|",
            ]
            for ch, m in chans.items():
                label, unit = CHANNELS.get(ch, (ch, ""))
                r2 = "n/a" if m.r2 is None else f"{m.r2:.4f}"
                lines.append(f"| {label} | {unit} | {r2} | {m.mae:.4g} | {m.rmse:.4g} |")
            lines.append("")
        return "\n".join(lines)


def _truths(batch: SequenceBatch) -> dict[str, dict[str, Tensor]]:
    latent: dict[str, Tensor] = {}
    for name in ("tangential_resistance", "normal_resistance", "loaded_mass"):
        value = getattr(batch, name)
        if value is not None:
            latent[name] = value
    sets: dict[str, dict[str, Tensor]] = {}
    if batch.motor_forces is not None:
        sets["noisy"] = {
            "hoist_force": batch.motor_forces[..., 0],
            "crowd_force": batch.motor_forces[..., 1],
            **latent,
        }
    if batch.clean_motor_forces is not None:
        sets["clean"] = {
            "hoist_force": batch.clean_motor_forces[..., 0],
            "crowd_force": batch.clean_motor_forces[..., 1],
            **latent,
        }
    if not sets and latent:
        sets["noisy"] = latent
    return sets


def evaluate_prediction(
    prediction: LoadPrediction, batch: SequenceBatch, *, info: dict[str, Any] | None = None
) -> EvaluationReport:
    """Metrics of ``prediction`` against the truths carried by ``batch`` (masked samples out).

    Raises:
        ValueError: the batch holds no truth at all (neither motor forces nor latent columns).
    """
    sets = _truths(batch)
    if not sets:
        raise ValueError(
            "the data has no truth to evaluate against: it needs hoist_force and crowd_force "
            "columns (or the synthetic latent columns)"
        )
    metrics: dict[str, dict[str, ChannelMetrics]] = {}
    for target, truths in sets.items():
        chans: dict[str, ChannelMetrics] = {}
        for ch in CHANNELS:
            pred = getattr(prediction, ch)
            if pred is None or ch not in truths:
                continue
            chans[ch] = channel_metrics(pred, truths[ch], batch.mask)
        metrics[target] = chans
    return EvaluationReport(cycles=batch.batch_size, metrics=metrics, info=dict(info or {}))


def predict_batch(
    model: nn.Module,
    batch: SequenceBatch,
    *,
    material: Any = None,
    chunk_size: int = 256,
) -> LoadPrediction:
    """Run ``model`` over ``batch`` in chunks of ``chunk_size`` cycles, without a graph.

    The chunks are concatenated back; each chunk is one vectorised forward pass.
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    parts: list[LoadPrediction] = []
    for start in range(0, batch.batch_size, chunk_size):
        sub = batch.select(slice(start, start + chunk_size))
        parts.append(model_forward(model, sub, material))
    if len(parts) == 1:
        return parts[0]
    out: dict[str, Tensor | None] = {}
    for name in OUTPUT_NAMES:
        values = [getattr(p, name) for p in parts]
        out[name] = None if any(v is None for v in values) else torch.cat(values, dim=0)
    hoist, crowd = out.pop("hoist_force"), out.pop("crowd_force")
    assert hoist is not None and crowd is not None
    return LoadPrediction(hoist_force=hoist, crowd_force=crowd, **out)


def evaluate_model(
    model: nn.Module,
    batch: SequenceBatch,
    *,
    material: Any = None,
    chunk_size: int = 256,
    info: dict[str, Any] | None = None,
) -> EvaluationReport:
    """Predict ``batch`` with ``model`` (`predict_batch`) and evaluate the prediction."""
    pred = predict_batch(model, batch, material=material, chunk_size=chunk_size)
    return evaluate_prediction(pred, batch, info=info)


def write_report(
    report: EvaluationReport, out: str | os.PathLike[str], *, title: str = "Evaluation"
) -> tuple[Path, Path]:
    """Write ``<out>.json`` and ``<out>.md`` (a suffix on ``out`` is dropped); return both."""
    stem = Path(out)
    if stem.suffix in (".json", ".md"):
        stem = stem.with_suffix("")
    stem.parent.mkdir(parents=True, exist_ok=True)
    json_path = stem.with_name(stem.name + ".json")
    md_path = stem.with_name(stem.name + ".md")
    json_path.write_text(json.dumps(report.to_dict(), indent=2) + "\n", encoding="utf-8")
    md_path.write_text(report.to_markdown(title) + "\n", encoding="utf-8")
    return json_path, md_path
