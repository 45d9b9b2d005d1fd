"""`hpinn reproduce --quick`: every table and plot of the study is produced."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hpinn.cli import build_app

app = build_app()


def test_quick_study_writes_tables_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "reports"
    r = CliRunner().invoke(app, ["reproduce", "--quick", "--out", str(out), "--threads", "1"])
    assert r.exit_code == 0, r.output
    readme = (out / "README.md").read_text()
    for heading in ("Table 1: hoist force", "Table 2: crowd force", "Table 3: normal resistance",
                    "Table 5 style", "Sample efficiency", "Training time"):  # fmt: skip
        assert heading in readme
    assert "| 25 % |" in readme and "0.55" in readme  # the paper's 0-noise hoist RMSE beside
    figures = json.loads((out / "study.json").read_text())
    assert set(figures["comparison"]) == {"analytical", "lstm", "hpinn"}
    for other in ("lstm", "analytical"):  # RMSE ratios against the noisy and the clean targets
        for target, suffix in (("noisy", ""), ("clean", "_clean")):
            rmse = {
                kind: figures["comparison"][kind]["test"]["metrics"][target]["hoist_force"]["rmse"]
                for kind in ("hpinn", other)
            }
            ratio = figures["ratios"][f"hpinn_over_{other}_hoist_force{suffix}"]
            assert ratio == pytest.approx(rmse["hpinn"] / rmse[other])
    assert [r["train_cycles"] for r in figures["sample_efficiency"]["hpinn"]] == [10, 32]
    for png in ("fig9-hoist.png", "fig10-crowd.png", "fig11-normal-resistance.png",
                "fn-scatter.png", "sample-efficiency.png"):  # fmt: skip
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a rerun reuses the datasets and the finished runs
    before = (out / "runs" / "hpinn-n00" / "summary.json").stat().st_mtime_ns
    r = CliRunner().invoke(app, ["reproduce", "--quick", "--out", str(out), "--threads", "1"])
    assert r.exit_code == 0, r.output
    assert (out / "runs" / "hpinn-n00" / "summary.json").stat().st_mtime_ns == before
    assert "simulated" not in r.output and "trained" not in r.output


def test_quick_default_folder_never_overwrites_the_full_study(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import hpinn.study as study

    seen: list[Path] = []

    def fake_run_study(config: object, out: Path, log: object) -> object:
        seen.append(out)
        raise SystemExit(0)

    monkeypatch.setattr(study, "run_study", fake_run_study)
    monkeypatch.chdir(tmp_path)
    for args, expected in ((["--quick"], Path("reports/_quick")), ([], Path("reports"))):
        CliRunner().invoke(app, ["reproduce", *args])
        assert seen[-1] == expected
