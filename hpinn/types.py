"""Shape-annotated types shared by physics, data, models, training and the service.

Shapes use these letters:

* ``B`` – batch (cycles or windows), ``T`` – time steps, ``2`` – the two joints (ψ, r).
* ``(B, T, 2)`` joint vectors ``q, q̇, q̈`` ordered ``[psi, r]``; ``(B, T, 2, 2)`` mass matrices.

Every tensor is in SI units (rad, m, s, kg, N, J). Variable-length cycles are padded at the end
and described by ``mask`` (True where a sample is real).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

__all__ = ["LoadPrediction", "SequenceBatch"]


@dataclass(frozen=True)
class SequenceBatch:
    """A batch of digging-trajectory sequences, padded to a common length ``T``.

    Attributes:
        q: ``(B, T, 2)`` joint positions ``[psi (rad), r (m)]``.
        qd: ``(B, T, 2)`` joint velocities ``[psi_dot (rad/s), r_dot (m/s)]``.
        qdd: ``(B, T, 2)`` joint accelerations ``[psi_ddot (rad/s²), r_ddot (m/s²)]``.
        depth: ``(B, T)`` depth of the teeth below the pile surface (m, ≥ 0).
        dt: ``(B,)`` sampling interval of each sequence (s); uniform within a sequence.
        mask: ``(B, T)`` bool, True on real samples, False on end padding.
        motor_forces: ``(B, T, 2)`` measured ``[hoist_force, crowd_force]`` (N), or None when
            the batch is only to be predicted.
        tangential_resistance: ``(B, T)`` true F_t (N); synthetic data only, else None.
        normal_resistance: ``(B, T)`` true F_n (N); synthetic data only, else None.
        loaded_mass: ``(B, T)`` true m_t (kg); synthetic data only, else None.
        clean_motor_forces: ``(B, T, 2)`` noise-free motor forces (N); synthetic data only.
        cycle_ids: the cycle identifiers of the rows, for reports; may be empty.
    """

    q: Tensor
    qd: Tensor
    qdd: Tensor
    depth: Tensor
    dt: Tensor
    mask: Tensor
    motor_forces: Tensor | None = None
    tangential_resistance: Tensor | None = None
    normal_resistance: Tensor | None = None
    loaded_mass: Tensor | None = None
    clean_motor_forces: Tensor | None = None
    cycle_ids: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.q.ndim != 3 or self.q.shape[-1] != 2:
            raise ValueError(
                f"SequenceBatch.q must have shape (B, T, 2), got {tuple(self.q.shape)}"
            )
        b, t, _ = self.q.shape
        for name in ("qd", "qdd"):
            shape = tuple(getattr(self, name).shape)
            if shape != (b, t, 2):
                raise ValueError(f"SequenceBatch.{name} must have shape {(b, t, 2)}, got {shape}")
        for name in ("depth", "mask"):
            shape = tuple(getattr(self, name).shape)
            if shape != (b, t):
                raise ValueError(f"SequenceBatch.{name} must have shape {(b, t)}, got {shape}")
        if tuple(self.dt.shape) != (b,):
            raise ValueError(f"SequenceBatch.dt must have shape {(b,)}, got {tuple(self.dt.shape)}")
        if self.mask.dtype != torch.bool:
            raise ValueError(f"SequenceBatch.mask must be torch.bool, got {self.mask.dtype}")

    @property
    def batch_size(self) -> int:
        return int(self.q.shape[0])

    @property
    def steps(self) -> int:
        return int(self.q.shape[1])

    def to(
        self, dtype: torch.dtype | None = None, device: torch.device | str | None = None
    ) -> SequenceBatch:
        """Return a copy with every floating tensor moved to ``dtype``/``device``."""
        changes: dict[str, object] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                if value.is_floating_point():
                    changes[f.name] = value.to(device=device, dtype=dtype)
                else:
                    changes[f.name] = value.to(device=device)
        return replace(self, **changes)  # type: ignore[arg-type]

    def select(self, index: Tensor | slice | list[int]) -> SequenceBatch:
        """Return the sub-batch of the rows ``index``."""
        changes: dict[str, object] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Tensor):
                changes[f.name] = value[index]
        if self.cycle_ids:
            idx = torch.arange(self.batch_size)[index].tolist()
            changes["cycle_ids"] = tuple(self.cycle_ids[i] for i in idx)
        return replace(self, **changes)  # type: ignore[arg-type]


@dataclass(frozen=True)
class LoadPrediction:
    """What every load model returns, per step, in SI units. All tensors ``(B, T)``.

    Attributes:
        hoist_force: hoist-rope tension F_r (N).
        crowd_force: crowd force along the handle F_h (N).
        tangential_resistance: F_t (N); None for a model that cannot estimate it (pure LSTM).
        normal_resistance: F_n (N); None for a model that cannot estimate it.
        kinetic_energy: T (J); None where not estimated.
        potential_energy: V (J), relative to the model's own reference; None where not estimated.
        loaded_mass: m_t (kg); None where not estimated.
    """

    hoist_force: Tensor
    crowd_force: Tensor
    tangential_resistance: Tensor | None = None
    normal_resistance: Tensor | None = None
    kinetic_energy: Tensor | None = None
    potential_energy: Tensor | None = None
    loaded_mass: Tensor | None = None

    @property
    def motor_forces(self) -> Tensor:
        """``(B, T, 2)`` stacked ``[hoist_force, crowd_force]``."""
        return torch.stack([self.hoist_force, self.crowd_force], dim=-1)
