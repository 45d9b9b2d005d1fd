"""Training the robot DeLaN: Adam on mini-batches of samples, early stopping, a time budget.

Trajectories, not samples, are split: ``test_fraction`` of them (drawn with ``seed``) are held
out as the test set (``test_split="none"``: none) and ``validation_fraction`` of the rest for
early stopping on the validation ``tau_mse``; with fewer than 3 trajectories the validation
samples are drawn from the training samples instead. The learning rate follows a cosine
decay from ``learning_rate`` to 5 % of it over ``epochs`` (or over the time budget, when
``time_limit_s`` is given). Writes ``<out>/checkpoint`` (kind ``robot-delan``) and
``<out>/history.json``.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from hpinn.checkpoint import save_checkpoint
from hpinn.models import DeLaNConfig
from hpinn.models._nets import Activation
from hpinn.robot.data import RobotDataset
from hpinn.robot.model import ROBOT_KIND, RobotDeLaN, evaluate_robot, robot_normalisation

__all__ = ["RobotTrainConfig", "RobotTrainResult", "fit_robot", "split_trajectories"]


@dataclass(frozen=True)
class RobotTrainConfig:
    """Hyper-parameters of `fit_robot`.

    Attributes:
        hidden, layers, activation: of both DeLaN networks (``DeLaNConfig``).
        epochs: most passes over the training samples.
        batch_size: samples per Adam step.
        learning_rate: initial Adam step (cosine decay to 5 %).
        weight_decay: Adam L2 weight decay.
        seed: weights, split and shuffles.
        patience: stop after this many epochs without a better validation tau_mse.
        validation_fraction: share of the training trajectories for early stopping.
        test_fraction: share of the trajectories held out as the test set.
        test_split: ``"auto"`` (hold out ``test_fraction``) or ``"none"``.
        time_limit_s: stop after this wall time (s; None: no limit).
        threads: ``torch.set_num_threads`` (None: torch's choice).
        name, version: of the checkpoint.
    """

    hidden: int = 64
    layers: int = 2
    activation: Activation = "softplus"
    epochs: int = 500
    batch_size: int = 256
    learning_rate: float = 3e-3
    weight_decay: float = 0.0
    seed: int = 0
    patience: int = 50
    validation_fraction: float = 0.1
    test_fraction: float = 0.2
    test_split: Literal["auto", "none"] = "auto"
    time_limit_s: float | None = None
    threads: int | None = None
    name: str = "robot-delan"
    version: str = "1"

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> ValueError:
            return ValueError(f"RobotTrainConfig.{name} {why}, got {getattr(self, name)!r}")

        for name in ("hidden", "layers", "epochs", "batch_size", "patience"):
            if getattr(self, name) < 1:
                raise bad(name, "must be >= 1")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise bad("learning_rate", "must be > 0")
        for name in ("validation_fraction", "test_fraction"):
            if not 0 < getattr(self, name) < 1:
                raise bad(name, "must be in (0, 1)")
        if self.test_split not in ("auto", "none"):
            raise bad("test_split", "must be 'auto' or 'none'")
        if self.time_limit_s is not None and not self.time_limit_s > 0:
            raise bad("time_limit_s", "must be > 0 or None")

    def delan_config(self, n_dof: int) -> DeLaNConfig:
        return DeLaNConfig(n_dof=n_dof, hidden=self.hidden, layers=self.layers,
                           activation=self.activation)  # fmt: skip


@dataclass(frozen=True)
class RobotTrainResult:
    """What `fit_robot` returns.

    Attributes:
        checkpoint_path: ``<out>/checkpoint``.
        metrics: ``validation`` and (with a test set) ``test`` `RobotEvaluation` dicts.
        test_trajectories: ids held out as the test set.
        epochs_run, best_epoch, elapsed_s: of the run.
        stopped_early: patience ran out; ``timed_out``: the time budget did.
        still_improving: stopped by the epoch cap or the time budget while the validation
            tau_mse had improved within the last ``patience`` epochs.
    """

    checkpoint_path: Path
    metrics: dict[str, Any]
    test_trajectories: tuple[str, ...]
    epochs_run: int
    best_epoch: int
    elapsed_s: float
    stopped_early: bool
    timed_out: bool
    still_improving: bool
    history: list[dict[str, Any]] = field(default_factory=list)


def split_trajectories(
    ids: tuple[str, ...], config: RobotTrainConfig
) -> tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]:
    """(train, validation, test) trajectory ids; validation empty below 3 trajectories."""
    rng = np.random.default_rng(config.seed)
    order = [ids[i] for i in rng.permutation(len(ids))]
    n_test = 0
    if config.test_split == "auto" and len(ids) >= 3:
        n_test = max(1, round(config.test_fraction * len(ids)))
    test, pool = order[:n_test], order[n_test:]
    n_val = max(1, round(config.validation_fraction * len(pool))) if len(pool) >= 3 else 0
    val, train = pool[:n_val], pool[n_val:]
    return tuple(sorted(train)), tuple(sorted(val)), tuple(sorted(test))


def _tensors(data: RobotDataset, index: np.ndarray | None = None) -> list[torch.Tensor]:
    arrays = (data.q, data.qd, data.qdd, data.tau)
    return [torch.from_numpy(a if index is None else a[index]).float() for a in arrays]


def fit_robot(
    config: RobotTrainConfig, data: RobotDataset, out_dir: str | os.PathLike[str]
) -> RobotTrainResult:
    """Train a robot DeLaN on ``data``; write the best-on-validation checkpoint under ``out_dir``.

    Raises:
        ValueError: fewer than 2 training samples.
    """
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    train_ids, val_ids, test_ids = split_trajectories(data.trajectory_ids, config)
    train = data.subset(train_ids)
    if train.n_samples < 2:
        raise ValueError(f"{data.source}: {train.n_samples} training sample(s); need >= 2")
    rng = np.random.default_rng([config.seed, 1])
    if val_ids:
        val = data.subset(val_ids)
        tr = _tensors(train)
    else:  # too few trajectories: validate on a seeded 10 % of the training samples
        order = rng.permutation(train.n_samples)
        n_val = max(1, round(config.validation_fraction * train.n_samples))
        val_idx, tr_idx = np.sort(order[:n_val]), np.sort(order[n_val:])
        val = RobotDataset(
            q=train.q[val_idx], qd=train.qd[val_idx], qdd=train.qdd[val_idx],
            tau=train.tau[val_idx], trajectory=train.trajectory[val_idx], joints=train.joints,
            source=train.source, fingerprint=train.fingerprint,
        )  # fmt: skip
        tr = _tensors(train, tr_idx)
    normalisation = robot_normalisation(train)
    torch.manual_seed(config.seed)
    delan_config = config.delan_config(data.n_dof)
    model = RobotDeLaN(delan_config, normalisation)
    opt = torch.optim.Adam(model.parameters(), lr=config.learning_rate,
                           weight_decay=config.weight_decay)  # fmt: skip
    n = tr[0].shape[0]
    best, best_epoch, bad = math.inf, 0, 0
    history: list[dict[str, Any]] = []
    stopped_early = timed_out = False
    epochs_run = 0
    best_state: dict[str, torch.Tensor] = {}

    def progress_fraction(epoch: int) -> float:
        frac = (epoch - 1) / max(1, config.epochs - 1)
        if config.time_limit_s is not None:
            frac = max(frac, (time.perf_counter() - start) / config.time_limit_s)
        return min(1.0, frac)

    for epoch in range(1, config.epochs + 1):
        t0 = time.perf_counter()
        lr = config.learning_rate * (
            0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress_fraction(epoch)))
        )
        for group in opt.param_groups:
            group["lr"] = lr
        model.train()
        gen = torch.Generator().manual_seed(config.seed * 1_000_003 + epoch)
        perm = torch.randperm(n, generator=gen)
        total = 0.0
        steps = 0
        for s in range(0, n, config.batch_size):
            idx = perm[s : s + config.batch_size]
            opt.zero_grad(set_to_none=True)
            loss = model.loss(*(t[idx] for t in tr))
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            total += float(loss.detach())
            steps += 1
        v = evaluate_robot(model, val).tau_mse
        epochs_run = epoch
        improved = v < best * (1 - 1e-4)
        if improved:
            best, best_epoch, bad = v, epoch, 0
            best_state = {k: t.detach().clone() for k, t in model.state_dict().items()}
        else:
            bad += 1
        history.append({"epoch": epoch, "loss": total / max(1, steps), "val_tau_mse": v,
                        "learning_rate": lr, "epoch_s": time.perf_counter() - t0})  # fmt: skip
        if not math.isfinite(v):
            raise FloatingPointError(f"epoch {epoch}: validation tau_mse is {v}; lower the lr")
        if bad >= config.patience and epoch < config.epochs:
            stopped_early = True
            break
        if config.time_limit_s is not None and time.perf_counter() - start >= config.time_limit_s:
            timed_out = epoch < config.epochs
            break
    model.load_state_dict(best_state)
    still_improving = not stopped_early and epochs_run - best_epoch < config.patience
    metrics: dict[str, Any] = {"validation": evaluate_robot(model, val).to_dict()}
    if test_ids:
        metrics["test"] = evaluate_robot(model, data.subset(test_ids)).to_dict()
    elapsed = time.perf_counter() - start
    save_checkpoint(
        model,
        out / "checkpoint",
        kind=ROBOT_KIND,
        name=config.name,
        version=config.version,
        architecture=delan_config.to_dict(),
        normalisation=normalisation,
        shovel={},
        material={},
        data_fingerprint=data.fingerprint,
        metrics=metrics,
        training={
            "hyperparameters": asdict(config), "seed": config.seed, "best_epoch": best_epoch,
            "epochs_run": epochs_run, "elapsed_s": elapsed, "stopped_early": stopped_early,
            "timed_out": timed_out, "still_improving": still_improving,
            "split": {"source": "drawn" if test_ids else "none", "test": list(test_ids),
                      "validation": list(val_ids)},
            "samples": {"train": int(n), "validation": val.n_samples},
            "torch_version": torch.__version__, "threads": torch.get_num_threads(),
        },
    )  # fmt: skip
    (out / "history.json").write_text(json.dumps(history, indent=1) + "\n", encoding="utf-8")
    return RobotTrainResult(
        checkpoint_path=out / "checkpoint", metrics=metrics, test_trajectories=test_ids,
        epochs_run=epochs_run, best_epoch=best_epoch, elapsed_s=elapsed,
        stopped_early=stopped_early, timed_out=timed_out, still_improving=still_improving,
        history=history,
    )  # fmt: skip
