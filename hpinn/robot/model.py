"""The robot DeLaN: a feed-forward DeLaN with the scales of its training data, and tau_mse.

    τ̂ = H(q) q̈ + c(q, q̇) + g(q)        (Lutter et al. 2019; `hpinn.models.DeLaN`)

Training minimises the mean over samples and joints of ((τ̂ − τ) / σ_τ)², σ_τ the standard
deviation of each joint's measured torque, so that joints with different units weigh alike.
The scales (q mean/scale, a mass scale per joint, a potential scale, σ_τ) come from the
training samples and are stored in the checkpoint's ``normalisation`` and as buffers.

``tau_mse`` (`evaluate_robot`) is the DeLaN reference's figure: Σ_joints (τ̂ − τ)², averaged
over the samples, in the data's own units (N²·m²).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from hpinn.models import DeLaN, DeLaNConfig
from hpinn.robot.data import RobotDataset

__all__ = [
    "ROBOT_KIND",
    "RobotDeLaN",
    "RobotEvaluation",
    "evaluate_robot",
    "load_robot_checkpoint",
    "robot_normalisation",
]

ROBOT_KIND = "robot-delan"
"""Manifest ``kind`` of a robot DeLaN checkpoint (the shovel's DeLaN load model is ``delan``)."""


def robot_normalisation(data: RobotDataset) -> dict[str, Any]:
    """Scales of a training set (JSON-ready).

    ``mass_scale_i`` = σ(τ_i)/σ(q̈_i) (a torque-per-acceleration scale), ``potential_scale`` =
    mean_i σ(τ_i)·q_scale_i (so that ∂V/∂q_i is of the order of the torques).
    """
    q_scale = np.maximum(data.q.std(axis=0), 1e-6)
    tau_scale = np.maximum(data.tau.std(axis=0), 1e-12)
    qdd_scale = np.maximum(data.qdd.std(axis=0), 1e-6)
    return {
        "joints": list(data.joints),
        "q_mean": data.q.mean(axis=0).tolist(),
        "q_scale": q_scale.tolist(),
        "mass_scale": (tau_scale / qdd_scale).tolist(),
        "potential_scale": float(np.mean(tau_scale * q_scale)),
        "tau_scale": tau_scale.tolist(),
    }


class RobotDeLaN(nn.Module):
    """Feed-forward DeLaN for an n-joint robot with its data scales (see the module doc)."""

    def __init__(self, config: DeLaNConfig, normalisation: dict[str, Any]) -> None:
        super().__init__()
        n = config.n_dof
        for key in ("q_mean", "q_scale", "mass_scale", "tau_scale"):
            if len(normalisation[key]) != n:
                raise ValueError(f"normalisation {key} has {len(normalisation[key])} entries, "
                                 f"the DeLaN has {n} joints")  # fmt: skip
        self.config = config
        self.normalisation = dict(normalisation)
        self.delan = DeLaN(
            config,
            q_mean=torch.tensor(normalisation["q_mean"], dtype=torch.float32),
            q_scale=torch.tensor(normalisation["q_scale"], dtype=torch.float32),
            mass_scale=torch.tensor(normalisation["mass_scale"], dtype=torch.float32),
            potential_scale=float(normalisation["potential_scale"]),
        )
        self.tau_scale: Tensor
        self.register_buffer(
            "tau_scale", torch.tensor(normalisation["tau_scale"], dtype=torch.float32)
        )

    def forward(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """τ̂ ``(..., n)`` for joint vectors ``(..., n)``."""
        return self.delan.inverse_dynamics(q, qd, qdd).tau

    def loss(self, q: Tensor, qd: Tensor, qdd: Tensor, tau: Tensor) -> Tensor:
        """Mean squared normalised torque error (module doc)."""
        return ((self(q, qd, qdd) - tau) / self.tau_scale).square().mean()


@dataclass(frozen=True)
class RobotEvaluation:
    """Torque errors of a robot DeLaN on a dataset.

    Attributes:
        tau_mse: Σ_joints (τ̂ − τ)² averaged over samples (the DeLaN reference's figure).
        tau_mse_per_joint: mean (τ̂_i − τ_i)² per joint.
        relative: tau_mse / mean Σ_joints τ² (scale-free; 0 is perfect).
        samples: number of samples.
    """

    tau_mse: float
    tau_mse_per_joint: tuple[float, ...]
    relative: float
    samples: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "tau_mse": self.tau_mse,
            "tau_mse_per_joint": list(self.tau_mse_per_joint),
            "relative": self.relative,
            "samples": self.samples,
        }


def predict_robot(model: RobotDeLaN, data: RobotDataset, *, chunk: int = 65536) -> np.ndarray:
    """τ̂ ``(N, n)`` float64 for every sample of ``data``."""
    if data.n_dof != model.config.n_dof:
        raise ValueError(
            f"{data.source} has {data.n_dof} joints, the checkpoint's DeLaN {model.config.n_dof}"
        )
    dtype = next(model.parameters()).dtype
    out = []
    model.eval()
    with torch.inference_mode():
        for s in range(0, data.n_samples, chunk):
            args = [
                torch.from_numpy(a[s : s + chunk]).to(dtype) for a in (data.q, data.qd, data.qdd)
            ]
            out.append(model(*args).double().numpy())
    return np.concatenate(out) if out else np.zeros((0, data.n_dof))


def evaluate_robot(model: RobotDeLaN, data: RobotDataset) -> RobotEvaluation:
    """``tau_mse`` of ``model`` on every sample of ``data`` (see `RobotEvaluation`)."""
    err = predict_robot(model, data) - data.tau
    sq = err**2
    denom = float((data.tau**2).sum(axis=1).mean())
    return RobotEvaluation(
        tau_mse=float(sq.sum(axis=1).mean()),
        tau_mse_per_joint=tuple(float(v) for v in sq.mean(axis=0)),
        relative=float(sq.sum(axis=1).mean() / denom) if denom > 0 else float("nan"),
        samples=data.n_samples,
    )


def load_robot_checkpoint(path: str | os.PathLike[str]) -> RobotDeLaN:
    """Rebuild a ``robot-delan`` checkpoint (sha256 verified) in eval mode.

    Raises:
        hpinn.checkpoint.CheckpointError: bad checkpoint, or not of kind ``robot-delan``.
    """
    from hpinn.checkpoint import CheckpointError, load_state

    state = load_state(path)
    m = state.manifest
    if m.kind != ROBOT_KIND:
        raise CheckpointError(
            f"{path}: a '{m.kind}' checkpoint, not a robot DeLaN ('{ROBOT_KIND}')"
        )
    try:
        model = RobotDeLaN(DeLaNConfig.from_dict(dict(m.architecture)), dict(m.normalisation))
        model.load_state_dict(state.tensors, strict=True)
    except (ValueError, KeyError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: cannot rebuild the robot DeLaN: {exc}") from exc
    return model.eval()
