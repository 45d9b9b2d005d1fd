"""`hpinn predict`, and the guards' and split messages of `hpinn evaluate` / `hpinn train`."""

from __future__ import annotations

import json
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from hpinn.cli import build_app
from hpinn.data import Dataset, load_dataset, write_dataset
from hpinn.physics.config import load_material, load_shovel
from hpinn.simulate.simulator import SimulationConfig, simulate

CLI = build_app()


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("predict")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.func's first call (2.13)
        result = simulate(
            SimulationConfig(
                shovel=load_shovel("wk55"), material=load_material("ore"), n_cycles=8,
                noise=0.02, seed=3,
            )
        )  # fmt: skip
    data = write_dataset(result.dataset, root / "data.parquet")
    r = CliRunner().invoke(CLI, ["train", "--model", "analytical", "--data", str(data),
                                 "--out", str(root / "run")])  # fmt: skip
    assert r.exit_code == 0, r.output
    ds = load_dataset(data)
    # another shovel's file: handle 10 % heavier in the metadata, same samples
    meta = replace(
        ds.meta, shovel=replace(ds.meta.shovel, handle_mass=1.1 * ds.meta.shovel.handle_mass)
    )
    other = write_dataset(ds.with_meta(meta), root / "other.parquet")
    # measured forces that the model cannot explain (hoist x2 on every cycle)
    table = ds.to_table()
    cols = {name: table.column(name).to_numpy() for name in table.column_names}
    cols["hoist_force"] = cols["hoist_force"] * 2.0
    broken = write_dataset(Dataset.from_frame(cols, ds.meta), root / "broken.parquet")
    return {"data": data, "other": other, "broken": broken, "ckpt": root / "run" / "checkpoint"}


def test_predict_writes_every_output_per_sample(files: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "pred.parquet"
    r = CliRunner().invoke(CLI, ["predict", "--checkpoint", str(files["ckpt"]),
                                 "--data", str(files["data"]), "--out", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    table = pq.read_table(out)
    ds = load_dataset(files["data"])
    assert table.num_rows == ds.n_samples
    for name in ("cycle_id", "t", "hoist_force", "crowd_force", "tangential_resistance",
                 "normal_resistance", "loaded_mass", "kinetic_energy", "potential_energy",
                 "hoist_force_measured", "consistency_warning"):  # fmt: skip
        assert name in table.column_names, name
    np.testing.assert_allclose(table.column("hoist_force_measured").to_numpy(),
                               ds.column("hoist_force"))  # fmt: skip
    pred = table.column("hoist_force").to_numpy()
    assert np.corrcoef(pred, ds.column("hoist_force"))[0, 1] > 0.9
    info = json.loads(table.schema.metadata[b"hpinn_predict"])
    assert info["warnings"] == [] and not table.column("consistency_warning").to_numpy().any()
    assert json.loads(r.stdout.strip().splitlines()[-1])["rows"] == ds.n_samples


def test_predict_and_evaluate_warn_on_another_shovel(
    files: dict[str, Path], tmp_path: Path
) -> None:
    runner = CliRunner()
    out = tmp_path / "p.parquet"
    r = runner.invoke(CLI, ["predict", "--checkpoint", str(files["ckpt"]),
                            "--data", str(files["other"]), "--out", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "warning: the data's shovel" in r.stderr and "handle_mass" in r.stderr
    assert (
        "handle_mass" in json.loads(pq.read_schema(out).metadata[b"hpinn_predict"])["warnings"][0]
    )
    ckpt = str(files["ckpt"])
    r = runner.invoke(CLI, ["evaluate", "--checkpoint", ckpt, "--data", str(files["other"]),
                            "--out", str(tmp_path / "rep")])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "warning: the data's shovel" in r.stderr
    r = runner.invoke(CLI, ["evaluate", "--checkpoint", ckpt, "--data", str(files["data"]),
                            "--out", str(tmp_path / "rep2")])  # fmt: skip
    assert r.exit_code == 0 and "warning" not in r.stderr


def test_predict_flags_cycles_the_model_cannot_explain(
    files: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "b.parquet"
    r = CliRunner().invoke(CLI, ["predict", "--checkpoint", str(files["ckpt"]),
                                 "--data", str(files["broken"]), "--out", str(out)])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "hoist force" in r.stderr and "validation RMSE" in r.stderr
    assert pq.read_table(out).column("consistency_warning").to_numpy().all()


def test_train_says_what_is_held_out(files: dict[str, Path], tmp_path: Path) -> None:
    ds = load_dataset(files["data"])
    unsplit = write_dataset(ds.with_meta(replace(ds.meta, split=None)), tmp_path / "u.parquet")
    runner = CliRunner()
    r = runner.invoke(CLI, ["train", "--model", "analytical", "--data", str(unsplit),
                            "--out", str(tmp_path / "a")], terminal_width=300)  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "the file records none: 2 of 8 cycles" in " ".join(r.stderr.split())
    r = runner.invoke(CLI, ["train", "--model", "analytical", "--data", str(unsplit),
                            "--test-split", "recorded", "--out", str(tmp_path / "b")],
                       terminal_width=300)  # fmt: skip
    assert r.exit_code != 0
    assert "no recorded train/test split" in " ".join(r.output.replace("│", " ").split())
