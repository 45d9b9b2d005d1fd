"""Evaluation: the paper's metrics (Eqs. 18-20, DESIGN §5), reports, and the reproduction study.

* `channel_metrics` / `ChannelMetrics` – mean per-cycle R², pooled MAE and RMSE of one channel.
* `evaluate_model`, `evaluate_prediction`, `EvaluationReport`, `write_report` – per channel,
  against the noisy (recorded) and the clean targets; JSON and Markdown.
* `hpinn.evaluate.study` – the paper's study (`hpinn reproduce`).
"""

from hpinn.evaluate.metrics import ChannelMetrics, channel_metrics
from hpinn.evaluate.report import (
    CHANNELS,
    EvaluationReport,
    evaluate_model,
    evaluate_prediction,
    predict_batch,
    write_report,
)

__all__ = [
    "CHANNELS",
    "ChannelMetrics",
    "EvaluationReport",
    "channel_metrics",
    "evaluate_model",
    "evaluate_prediction",
    "predict_batch",
    "write_report",
]
