"""The generic DeLaN on a simulated 2-link planar arm: data, training, tau_mse, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hpinn.checkpoint import verify
from hpinn.cli import build_app
from hpinn.robot import (
    RobotDataError,
    RobotDataset,
    RobotTrainConfig,
    TwoLinkArm,
    evaluate_robot,
    fit_robot,
    load_robot_checkpoint,
    load_robot_dataset,
    two_link_dataset,
)
from hpinn.robot.two_link import two_link_torque

CLI = build_app()


def test_closed_form_two_link_matches_pinocchio() -> None:
    pin = pytest.importorskip("pinocchio")
    arm = TwoLinkArm()
    model = pin.Model()
    model.gravity.linear = np.array([0.0, -arm.gravity, 0.0])
    parent = 0
    for k, (m, length) in enumerate(((arm.m1, arm.l1), (arm.m2, arm.l2))):
        offset = np.zeros(3) if k == 0 else np.array([arm.l1, 0.0, 0.0])
        joint = model.addJoint(parent, pin.JointModelRZ(), pin.SE3(np.eye(3), offset), f"j{k}")
        rod = np.diag([1e-9, m * length**2 / 12, m * length**2 / 12])
        model.appendBodyToJoint(
            joint, pin.Inertia(m, np.array([length / 2, 0.0, 0.0]), rod), pin.SE3.Identity()
        )
        parent = joint
    pdata = model.createData()
    rng = np.random.default_rng(0)
    q, qd, qdd = (rng.normal(size=(20, 2)) for _ in range(3))
    ours = two_link_torque(arm, q, qd, qdd)
    for i in range(20):
        ref = pin.rnea(model, pdata, q[i], qd[i], qdd[i])
        np.testing.assert_allclose(ours[i], ref, rtol=1e-10, atol=1e-10)


def _columns(n: int = 6) -> dict[str, object]:
    cols: dict[str, object] = {"trajectory_id": ["a"] * 3 + ["b"] * 3}
    for p in ("q", "qd", "qdd", "tau"):
        for j in (1, 2):
            cols[f"{p}_{j}"] = np.arange(n, dtype=float) + j
    return cols


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        (lambda c: c.pop("trajectory_id"), "no 'trajectory_id'"),
        (lambda c: c.pop("tau_2"), "'tau_2' is missing"),
        (lambda c: c.update(qd_3=[0.0] * 6), "'qd_3' is unexpected"),
        (lambda c: c.update(q_2=[0.0, 1, 2, np.nan, 4, 5]), "'q_2', row 3"),
        (lambda c: [c.pop(k) for k in ("q_1", "qd_1", "qdd_1", "tau_1")], "from 0 or 1"),
    ],
)
def test_bad_tables_name_the_column(change: object, fragment: str) -> None:
    cols = _columns()
    change(cols)  # type: ignore[operator]
    with pytest.raises(RobotDataError, match=fragment.replace("(", r"\(")):
        RobotDataset.from_columns(cols)


def test_any_joint_count_and_csv_round_trip(tmp_path: Path) -> None:
    data = RobotDataset.from_columns(_columns())
    assert data.n_dof == 2 and data.joints == (1, 2) and data.trajectory_ids == ("a", "b")
    again = load_robot_dataset(data.write(tmp_path / "r.csv"))
    assert again.fingerprint == data.fingerprint
    three: dict[str, list[object]] = {"trajectory_id": ["t"] * 4}
    for p in ("q", "qd", "qdd", "tau"):
        for j in range(3):
            three[f"{p}_{j}"] = [0.1 * j, 0.2, 0.3, 0.4]
    assert RobotDataset.from_columns(three).n_dof == 3


def test_delan_learns_two_link_dynamics(tmp_path: Path) -> None:
    data = two_link_dataset(10, duration=2.0, dt=0.02, seed=1)
    cfg = RobotTrainConfig(epochs=60, batch_size=128, learning_rate=3e-3, seed=0, hidden=32)
    result = fit_robot(cfg, data, tmp_path)
    test = result.metrics["test"]
    assert result.test_trajectories and test["samples"] == 100 * len(result.test_trajectories)
    model = load_robot_checkpoint(result.checkpoint_path)
    part = data.subset(result.test_trajectories)
    assert evaluate_robot(model, part).tau_mse == pytest.approx(test["tau_mse"], rel=1e-6)
    # tau_mse is Σ over joints of the per-joint MSE, and far below the torque variance
    assert test["tau_mse"] == pytest.approx(sum(test["tau_mse_per_joint"]), rel=1e-9)
    variance = float(part.tau.var(axis=0).sum())
    assert test["tau_mse"] < 0.1 * variance  # R² > 0.9 on unseen trajectories
    untrained = fit_robot(
        RobotTrainConfig(epochs=1, learning_rate=1e-9, hidden=32), data, tmp_path / "u"
    ).metrics["test"]["tau_mse"]
    assert test["tau_mse"] < 0.05 * untrained


def test_cli_train_delan_then_evaluate_reports_tau_mse(tmp_path: Path) -> None:
    path = two_link_dataset(6, duration=1.0, dt=0.02, seed=2).write(tmp_path / "arm.parquet")
    runner = CliRunner()
    out = tmp_path / "run"
    r = runner.invoke(CLI, ["train", "--model", "delan", "--data", str(path), "--out", str(out),
                            "--epochs", "3", "--hidden", "16", "--seed", "1"])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "test split: 1 of 6 trajectories" in r.stderr
    manifest = verify(out / "checkpoint")
    assert manifest.kind == "robot-delan" and manifest.architecture["n_dof"] == 2
    stored = json.loads(r.stdout.strip().splitlines()[-1])["metrics"]["test"]["tau_mse"]
    report = tmp_path / "rep"
    r = runner.invoke(CLI, ["evaluate", "--checkpoint", str(out / "checkpoint"),
                            "--data", str(path), "--out", str(report)])  # fmt: skip
    assert r.exit_code == 0, r.output
    doc = json.loads(report.with_suffix(".json").read_text())
    assert doc["split"] == "test" and doc["tau_mse"] == pytest.approx(stored, rel=1e-6)
    assert "tau_mse" in report.with_suffix(".md").read_text()
    r = runner.invoke(CLI, ["train", "--model", "delan", "--data", str(path), "--out", str(out),
                            "--eta", "1"])  # fmt: skip
    assert r.exit_code != 0 and "--eta" in r.output
