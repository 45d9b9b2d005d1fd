"""`StudyConfig.noise_options` / `hpinn reproduce --noise-options`: own HPINN options per level."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hpinn.checkpoint import read_manifest
from hpinn.cli import build_app
from hpinn.study import NoiseOptions, StudyConfig

app = build_app()

OPTIONS = {"0.25": {"hpinn": {"normal_inputs": "cut"}, "epochs": 3, "lr_schedule": "cosine",
                    "weight_average_epochs": 1.0}}  # fmt: skip


def _reproduce(out: Path, options: dict[str, object]) -> str:
    r = CliRunner().invoke(app, ["reproduce", "--quick", "--out", str(out), "--threads", "1",
                                 "--noise-options", json.dumps(options)])  # fmt: skip
    assert r.exit_code == 0, r.output
    return r.output


def test_options_apply_at_their_level_only_and_key_the_cache(tmp_path: Path) -> None:
    out = tmp_path / "reports"
    _reproduce(out, OPTIONS)
    heavy = read_manifest(out / "runs" / "hpinn-n25" / "checkpoint")
    assert heavy.architecture["normal_inputs"] == "cut"
    hyper = heavy.training["hyperparameters"]
    assert hyper["epochs"] == 3 and hyper["lr_schedule"] == "cosine"
    assert hyper["weight_average_epochs"] == 1.0
    assert hyper["batch_size"] == StudyConfig.quick().batch_size  # not given: the study's
    for tag in ("n00", "n10"):  # the other levels keep the study's options
        other = read_manifest(out / "runs" / f"hpinn-{tag}" / "checkpoint")
        assert other.architecture["normal_inputs"] == "motion"
        assert other.training["hyperparameters"]["epochs"] == 2
        assert "weight_average_epochs" not in other.training["hyperparameters"]
    figures = json.loads((out / "study.json").read_text())
    assert figures["config"]["noise_options"][0]["hpinn"] == {"normal_inputs": "cut"}
    assert "HPINN options at 25 % noise" in (out / "README.md").read_text()
    # the same options: every run reused; other options at 25 %: that run alone is retrained
    assert "trained" not in _reproduce(out, OPTIONS)
    changed = {"0.25": {**OPTIONS["0.25"], "epochs": 4}}
    log = _reproduce(out, changed)
    assert "trained hpinn-n25" in log
    assert log.count("trained ") == 1, log
    assert (
        read_manifest(out / "runs" / "hpinn-n25" / "checkpoint").training["hyperparameters"][
            "epochs"
        ]
        == 4
    )


def test_options_are_checked() -> None:
    with pytest.raises(ValueError, match="not one of the noise levels"):
        StudyConfig(noise_options=(NoiseOptions(noise=0.3),))
    with pytest.raises(ValueError, match="given twice"):
        StudyConfig(noise_options=(NoiseOptions(noise=0.25), NoiseOptions(noise=0.25)))
    r = CliRunner().invoke(app, ["reproduce", "--quick", "--noise-options", '{"0.25": {"x": 1}}'])
    assert r.exit_code != 0 and "--noise-options" in r.output
    assert StudyConfig().noise_options == ()  # the default study: one set of options
