"""examples/fit_and_predict.py runs end to end (a smoke test on tiny settings)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_fit_and_predict_example_writes_data_checkpoint_and_figure(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location(
        "fit_and_predict", ROOT / "examples" / "fit_and_predict.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    figure = module.main(["--out", str(tmp_path), "--cycles", "8", "--epochs", "1"])
    assert figure == tmp_path / "prediction.png"
    assert figure.read_bytes()[:8] == PNG_SIGNATURE
    assert (tmp_path / "wk55.parquet").is_file()
    assert (tmp_path / "run" / "checkpoint" / "manifest.json").is_file()
