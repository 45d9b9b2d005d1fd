"""Evaluation: the paper's metrics (Eqs. 18-20, conventions §5) and reports.

* `channel_metrics` / `ChannelMetrics` – mean per-cycle R², pooled MAE and RMSE of one channel.
* `evaluate_model`, `evaluate_prediction`, `EvaluationReport`, `write_report` – per channel,
  against the noisy (recorded) and the clean targets; JSON and Markdown.
* `noise_ceiling` – R² of the clean truth against the noisy targets (what no model beats).

The paper's study (`hpinn reproduce`) is the package `hpinn.study`, one layer above.
"""

from hpinn.evaluate.metrics import ChannelMetrics, channel_metrics, noise_ceiling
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
    "noise_ceiling",
    "predict_batch",
    "write_report",
]
