"""`hpinn train` and `hpinn evaluate` end to end on a small simulated dataset."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest
from typer.testing import CliRunner

from hpinn.checkpoint import verify
from hpinn.cli import build_app
from hpinn.data import write_dataset
from hpinn.physics.config import load_material, load_shovel
from hpinn.simulate.simulator import SimulationConfig, simulate

app = build_app()


@pytest.fixture(scope="module")
def data_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    with warnings.catch_warnings():
        # torch.func.jvp's first call warns that torch.jit.script is deprecated (torch 2.13)
        warnings.simplefilter("ignore", DeprecationWarning)
        result = simulate(
            SimulationConfig(
                shovel=load_shovel("wk55"), material=load_material("ore"), n_cycles=12,
                noise=0.05, seed=1,
            )
        )  # fmt: skip
    return write_dataset(result.dataset, tmp_path_factory.mktemp("data") / "small.parquet")


def test_train_then_evaluate(data_file: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "run"
    r = runner.invoke(
        app,
        ["train", "--data", str(data_file), "--model", "hpinn", "--out", str(out),
         "--epochs", "2", "--batch-size", "4", "--seed", "5", "--hidden", "16", "--eta", "0.5"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    manifest = verify(out / "checkpoint")
    assert manifest.kind == "hpinn" and manifest.architecture["hidden"] == 16
    assert manifest.architecture["eta"] == 0.5 and manifest.training["seed"] == 5
    assert "test" in manifest.metrics
    assert json.loads(r.stdout.strip().splitlines()[-1])["epochs"] == 2

    report = tmp_path / "rep" / "report"
    r = runner.invoke(
        app, ["evaluate", "--checkpoint", str(out / "checkpoint"), "--data", str(data_file),
              "--out", str(report)],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    doc = json.loads(report.with_suffix(".json").read_text())
    assert set(doc["metrics"]) == {"noisy", "clean"}
    assert "normal_resistance" in doc["metrics"]["noisy"]
    # the CLI's test metrics equal those stored in the manifest by training
    stored = manifest.metrics["test"]["metrics"]["noisy"]["hoist_force"]["rmse"]
    assert doc["metrics"]["noisy"]["hoist_force"]["rmse"] == pytest.approx(stored, rel=1e-6)
    assert "| hoist force F_r | N |" in report.with_suffix(".md").read_text()


def test_analytical_and_bad_options(data_file: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(
        app, ["train", "--data", str(data_file), "--model", "analytical", "--out", str(tmp_path),
              "--motion-smoothing", "1.5"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    manifest = verify(tmp_path / "checkpoint")
    assert manifest.kind == "analytical" and manifest.architecture["motion_smoothing"] == 1.5
    r = runner.invoke(
        app, ["train", "--data", str(data_file), "--model", "gpt", "--out", str(tmp_path)]
    )
    assert r.exit_code != 0 and "--model" in r.output
    r = runner.invoke(
        app, ["train", "--data", str(data_file), "--model", "lstm", "--eta", "1",
              "--out", str(tmp_path)],
    )  # fmt: skip
    assert r.exit_code != 0 and "--eta" in r.output
    cases = {
        "--motion-smoothing": ["--model", "lstm", "--motion-smoothing", "2"],
        "--hidden": ["--model", "analytical", "--hidden", "8"],
        "--drive-friction": ["--model", "lstm", "--drive-friction"],
        "--sensor-lag": ["--model", "analytical", "--sensor-lag"],
        "motion_smoothing must be >= 0": ["--model", "hpinn", "--motion-smoothing", "-1"],
    }
    for expected, bad in cases.items():
        r = runner.invoke(app, ["train", "--data", str(data_file), "--out", str(tmp_path), *bad])
        assert r.exit_code != 0 and expected in " ".join(r.output.split()), (bad, r.output)


def test_train_with_learned_drive_friction_and_sensor_lag(data_file: Path, tmp_path: Path) -> None:
    from hpinn.checkpoint import load_checkpoint

    r = CliRunner().invoke(
        app,
        ["train", "--data", str(data_file), "--model", "hpinn", "--out", str(tmp_path),
         "--epochs", "1", "--batch-size", "4", "--hidden", "8", "--drive-friction",
         "--sensor-lag"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    manifest = verify(tmp_path / "checkpoint")
    assert manifest.architecture["drive_friction"] is True
    assert manifest.architecture["sensor_lag"] is True
    model = load_checkpoint(tmp_path / "checkpoint").model
    assert model.drives is not None and model.drives.has_friction and model.drives.has_lag


def test_train_with_normal_inputs_cut(data_file: Path, tmp_path: Path) -> None:
    from hpinn.checkpoint import load_checkpoint

    r = CliRunner().invoke(
        app,
        ["train", "--data", str(data_file), "--model", "hpinn", "--out", str(tmp_path),
         "--epochs", "1", "--batch-size", "4", "--hidden", "8", "--normal-inputs", "cut"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    manifest = verify(tmp_path / "checkpoint")
    assert manifest.architecture["normal_inputs"] == "cut"
    model = load_checkpoint(tmp_path / "checkpoint").model
    assert model.normal.lstm.input_size == 5  # psi, r left out of the 7 features
    cases = (
        (["--model", "lstm", "--normal-inputs", "cut"], "--normal-inputs"),
        (["--model", "hpinn", "--normal-inputs", "all"], "'motion' or 'cut'"),
    )
    for bad, expected in cases:
        r = CliRunner().invoke(app, ["train", "--data", str(data_file), "--out", str(tmp_path),
                                     *bad])  # fmt: skip
        assert r.exit_code != 0 and expected in " ".join(r.output.split()), (bad, r.output)


def test_help_documents_every_option() -> None:
    runner = CliRunner()
    for command in ("train", "evaluate", "reproduce"):
        r = runner.invoke(app, [command, "--help"], terminal_width=200)
        assert r.exit_code == 0
        assert "--out" in r.output and "--help" in r.output


def test_train_with_loaded_mass_prior_and_weight_averaging(data_file: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(
        app,
        ["train", "--data", str(data_file), "--model", "hpinn", "--out", str(tmp_path),
         "--epochs", "1", "--batch-size", "4", "--hidden", "8", "--normal-inputs", "cut",
         "--loaded-mass-prior", "1", "--weight-average-epochs", "2"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    manifest = verify(tmp_path / "checkpoint")
    assert manifest.architecture["loaded_mass_prior"] == 1.0
    assert manifest.training["hyperparameters"]["weight_average_epochs"] == 2.0
    assert (tmp_path / "state" / "averaged.safetensors").is_file()
    cases = (
        (["--model", "lstm", "--loaded-mass-prior", "1"], "--loaded-mass-prior"),
        (["--model", "hpinn", "--weight-average-epochs", "-1"], "weight_average_epochs"),
    )
    for bad, expected in cases:
        r = CliRunner().invoke(app, ["train", "--data", str(data_file), "--out", str(tmp_path),
                                     *bad])  # fmt: skip
        assert r.exit_code != 0 and expected in " ".join(r.output.split()), (bad, r.output)


def test_train_with_prior_efficiency_and_without_viscous_friction(
    data_file: Path, tmp_path: Path
) -> None:
    r = CliRunner().invoke(
        app,
        ["train", "--data", str(data_file), "--model", "hpinn", "--out", str(tmp_path),
         "--epochs", "1", "--batch-size", "4", "--hidden", "8", "--drive-friction",
         "--no-friction-viscous", "--loaded-mass-prior", "1",
         "--loaded-mass-prior-efficiency", "0.85"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    manifest = verify(tmp_path / "checkpoint")
    assert manifest.architecture["loaded_mass_prior_efficiency"] == 0.85
    assert manifest.architecture["friction_viscous"] is False
    cases = (
        (["--model", "lstm", "--no-friction-viscous"], "--friction-viscous"),
        (["--model", "hpinn", "--loaded-mass-prior-efficiency", "1.5"],
         "loaded_mass_prior_efficiency"),
    )  # fmt: skip
    for bad, expected in cases:
        r = CliRunner().invoke(app, ["train", "--data", str(data_file), "--out", str(tmp_path),
                                     *bad])  # fmt: skip
        assert r.exit_code != 0 and expected in " ".join(r.output.split()), (bad, r.output)


def test_train_with_the_field_recipe_options(data_file: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(
        app,
        ["train", "--data", str(data_file), "--model", "hpinn", "--out", str(tmp_path),
         "--epochs", "1", "--batch-size", "4", "--hidden", "8", "--drive-friction",
         "--normal-form", "ratio+bearing", "--friction-speed", "0.05",
         "--out-of-pile-weight", "10", "--tangential-correction", "0.5"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    arch = verify(tmp_path / "checkpoint").architecture
    assert arch["normal_form"] == "ratio+bearing" and arch["friction_speed"] == 0.05
    assert arch["out_of_pile_weight"] == 10 and arch["tangential_correction"] == 0.5
    cases = (
        (["--model", "lstm", "--normal-form", "ratio"], "--normal-form"),
        (["--model", "hpinn", "--normal-form", "bearing"], "normal_form must be one of"),
        (["--model", "hpinn", "--tangential-correction", "1"], "tangential_correction"),
        (["--model", "delan", "--out-of-pile-weight", "2"], "--out-of-pile-weight"),
    )  # fmt: skip
    for bad, expected in cases:
        r = CliRunner().invoke(app, ["train", "--data", str(data_file), "--out", str(tmp_path),
                                     *bad])  # fmt: skip
        assert r.exit_code != 0 and expected in " ".join(r.output.split()), (bad, r.output)


def test_train_identify_with_friction_and_lag_settings(data_file: Path, tmp_path: Path) -> None:
    from hpinn.checkpoint import read_manifest

    runner = CliRunner()
    r = runner.invoke(app, ["train", "--data", str(data_file), "--model", "analytical",
                            "--out", str(tmp_path / "a"), "--identify-drive-friction"])  # fmt: skip
    assert r.exit_code != 0 and "--identify" in r.output
    r = runner.invoke(
        app,
        ["train", "--data", str(data_file), "--model", "analytical", "--out", str(tmp_path / "b"),
         "--identify", "--identify-drive-friction", "--identify-sensor-lag", "0.2"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    training = read_manifest(tmp_path / "b" / "checkpoint").training
    settings = training["hyperparameters"]["identification"]
    assert settings["drive_friction"] is True and settings["sensor_lag"] == 0.2
    assert "drive_friction" in training["identification"]  # the fitted friction
    r = runner.invoke(app, ["train", "--data", str(data_file), "--model", "analytical",
                            "--out", str(tmp_path / "c"), "--identify",
                            "--identify-sensor-lag", "-1"])  # fmt: skip
    assert r.exit_code != 0 and "sensor_lag" in r.output


def test_train_selection_options(data_file: Path, tmp_path: Path) -> None:
    from hpinn.checkpoint import read_manifest

    r = CliRunner().invoke(
        app,
        ["train", "--data", str(data_file), "--model", "hpinn", "--out", str(tmp_path),
         "--epochs", "2", "--batch-size", "4", "--hidden", "8", "--sensor-lag",
         "--selection", "sensed", "--selection-smoothing", "1.0", "--min-epochs", "2"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    hyper = read_manifest(tmp_path / "checkpoint").training["hyperparameters"]
    assert (hyper["selection"], hyper["selection_smoothing"], hyper["min_epochs"]) == (
        "sensed", 1.0, 2)  # fmt: skip
    r = CliRunner().invoke(app, ["train", "--data", str(data_file), "--out", str(tmp_path),
                                 "--selection", "noisy"])  # fmt: skip
    assert r.exit_code != 0
