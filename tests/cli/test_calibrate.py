"""`hpinn calibrate`, and the interval columns of `hpinn predict` / coverage of `hpinn evaluate`."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from hpinn.checkpoint import default_checkpoint_path, read_manifest
from hpinn.cli import build_app
from hpinn.data import write_dataset
from hpinn.physics.config import load_material, load_shovel
from hpinn.simulate.simulator import SimulationConfig, simulate
from hpinn.uncertainty import LATENTS, calibration_of

CLI = build_app()


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("calibrate")
    out = {}
    for name, seed in (("cal", 40), ("test", 41)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # torch.func's first call
            data = simulate(SimulationConfig(shovel=load_shovel("wk55"),
                                             material=load_material("ore"), n_cycles=4,
                                             noise=0.1, seed=seed)).dataset  # fmt: skip
        out[name] = write_dataset(data, root / f"{name}.parquet")
    ckpt = root / "ck"
    shutil.copytree(default_checkpoint_path(), ckpt)
    out["ckpt"] = ckpt
    return out


def test_predict_without_calibration_writes_no_interval_columns(
    files: dict[str, Path], tmp_path: Path
) -> None:
    bare = tmp_path / "bare"
    shutil.copytree(default_checkpoint_path(), bare)
    out = tmp_path / "p.parquet"
    r = CliRunner().invoke(CLI, ["predict", "--checkpoint", str(bare), "--data",
                                 str(files["test"]), "--out", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "not calibrated" in r.stderr
    assert not [c for c in pq.read_table(out).column_names if c.endswith("_lower")]


def test_calibrate_then_predict_and_evaluate(files: dict[str, Path], tmp_path: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(CLI, ["calibrate", "--checkpoint", str(files["ckpt"]),
                            "--data", str(files["cal"])])  # fmt: skip
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    for name in LATENTS:
        assert summary["calibration_coverage"][name]["coverage"] >= 0.9
    cal = calibration_of(read_manifest(files["ckpt"]))
    assert cal is not None and cal.level == 0.9

    out = tmp_path / "p.parquet"
    r = runner.invoke(CLI, ["predict", "--checkpoint", str(files["ckpt"]), "--data",
                            str(files["test"]), "--out", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    table = pq.read_table(out)
    for name in LATENTS:
        lo, hi = table.column(f"{name}_lower").to_numpy(), table.column(f"{name}_upper").to_numpy()
        est = table.column(name).to_numpy()
        assert np.all(lo <= est) and np.all(est <= hi) and np.any(hi > lo)
    info = json.loads(table.schema.metadata[b"hpinn_predict"])
    assert info["intervals"]["level"] == 0.9

    r = runner.invoke(CLI, ["predict", "--checkpoint", str(files["ckpt"]), "--data",
                            str(files["test"]), "--out", str(tmp_path / "w.parquet"),
                            "--level", "0.95"])  # fmt: skip
    assert r.exit_code == 0, r.output
    wide = pq.read_table(tmp_path / "w.parquet")
    width = lambda t: np.mean(t.column("loaded_mass_upper").to_numpy()  # noqa: E731
                              - t.column("loaded_mass_lower").to_numpy())  # fmt: skip
    assert width(wide) > width(table)

    r = runner.invoke(CLI, ["evaluate", "--checkpoint", str(files["ckpt"]), "--data",
                            str(files["test"]), "--split", "all",
                            "--out", str(tmp_path / "rep")])  # fmt: skip
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "rep.json").read_text())
    rows = report["info"]["intervals"]["latents"]
    for name in LATENTS:
        assert 0.0 <= rows[name]["coverage"] <= 1.0 and rows[name]["mean_width"] > 0
    assert "Latent intervals (nominal 90%)" in (tmp_path / "rep.md").read_text()


def test_calibrate_refuses_a_level_outside_0_1(files: dict[str, Path]) -> None:
    r = CliRunner().invoke(CLI, ["calibrate", "--checkpoint", str(files["ckpt"]), "--data",
                                 str(files["cal"]), "--level", "1.5"])  # fmt: skip
    assert r.exit_code != 0 and "--level" in r.output


def test_calibrate_per_file_and_pooled(files: dict[str, Path], tmp_path: Path) -> None:
    ckpt = tmp_path / "ck"
    shutil.copytree(default_checkpoint_path(), ckpt)
    args = ["calibrate", "--checkpoint", str(ckpt), "--data", str(files["cal"]),
            "--data", str(files["test"])]  # fmt: skip
    r = CliRunner().invoke(CLI, args)
    assert r.exit_code == 0, r.output
    per_file = calibration_of(read_manifest(ckpt))
    assert per_file is not None and per_file.info["per_file"] is True
    assert len(per_file.info["groups"]) == 2 and per_file.info["cycles"] == 8
    r = CliRunner().invoke(CLI, [*args, "--pooled", "--perturbations", "each"])
    assert r.exit_code == 0, r.output
    pooled = calibration_of(read_manifest(ckpt))
    assert pooled is not None and pooled.info["groups"] is None
    assert len(pooled.perturbations) == 6
    for name in LATENTS:
        assert 0 < per_file.q(name) < np.inf and 0 < pooled.q(name) < np.inf
    r = CliRunner().invoke(CLI, [*args, "--perturbations", "nope"])
    assert r.exit_code != 0 and "--perturbations" in r.output


def test_calibrate_reports_the_case_gates_and_takes_one_type(
    files: dict[str, Path], tmp_path: Path
) -> None:
    """The summary names the case types' gates (none here: 4-cycle files have no block of
    40); ``--one-type`` is accepted and stores a calibration as well."""
    ckpt = tmp_path / "ck"
    shutil.copytree(default_checkpoint_path(), ckpt)
    for flag in ("--case-types", "--one-type"):
        r = CliRunner().invoke(CLI, ["calibrate", "--checkpoint", str(ckpt), "--data",
                                     str(files["cal"]), flag])  # fmt: skip
        assert r.exit_code == 0, r.output
        summary = json.loads(r.stdout.strip().splitlines()[-1])
        assert "case_gates" in summary and summary["case_gates"] is None
        cal = calibration_of(read_manifest(ckpt))
        assert cal is not None and (cal.dataset is None or not cal.dataset.gates)


def test_predict_reports_a_biased_case_type(files: dict[str, Path], tmp_path: Path) -> None:
    """A calibration whose gate every file exceeds: `hpinn predict` says so on stderr and
    records the file's type, Z and gate in the table's metadata; `hpinn evaluate` too."""
    from hpinn.checkpoint import set_uncertainty
    from hpinn.uncertainty import MATERIAL_PAIR, Calibration

    ckpt = tmp_path / "ck"
    shutil.copytree(default_checkpoint_path(), ckpt)
    floors = {k: 1.0 for k in LATENTS}
    q = {k: {"0.9": 2.0} for k in LATENTS}
    fallback = Calibration(level=0.9, floors=floors, quantiles=q)
    biased = Calibration(level=0.9, floors=floors, quantiles=q, block_windows=2,
                         perturbations=MATERIAL_PAIR)  # fmt: skip
    dataset = Calibration(level=0.9, floors=floors, quantiles=q, block_windows=2,
                          perturbations=MATERIAL_PAIR, unmeasured=fallback,
                          gates={"loaded_mass": 1e-9}, biased=biased)  # fmt: skip
    cal = Calibration(level=0.9, floors=floors, quantiles=q, unmeasured=fallback,
                      dataset=dataset)  # fmt: skip
    set_uncertainty(ckpt, cal.to_dict())
    out = tmp_path / "p.parquet"
    r = CliRunner().invoke(CLI, ["predict", "--checkpoint", str(ckpt), "--data",
                                 str(files["test"]), "--out", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "loaded_mass: the file's motor forces point at a shift" in r.stderr
    info = json.loads(pq.read_table(out).schema.metadata[b"hpinn_predict"])
    row = info["intervals"]["case_types"]["loaded_mass"]
    assert row["type"] == "biased" and row["z"] > row["gate"] == 1e-9
    r = CliRunner().invoke(CLI, ["evaluate", "--checkpoint", str(ckpt), "--data",
                                 str(files["test"]), "--split", "all",
                                 "--out", str(tmp_path / "rep")])  # fmt: skip
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "rep.json").read_text())
    assert report["info"]["intervals"]["case_types"]["loaded_mass"]["type"] == "biased"
