"""The normal-resistance network F_n (paper Eq. 6, §3.1, §4.3) with its physical constraints."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from hpinn.models._nets import lstm_outputs, sequential_numpy, softplus_numpy
from hpinn.physics._tensor import numpy_path

__all__ = ["NormalForm", "NormalResistanceNet", "NormalSign", "depth_gate"]

NormalSign = Literal["nonnegative", "free"]
NormalForm = Literal["scaled", "ratio", "ratio+bearing"]
NORMAL_FORMS: tuple[str, ...] = ("scaled", "ratio", "ratio+bearing")


def depth_gate(depth: Tensor, gate_depth: float) -> Tensor:
    """Smooth contact gate g(d) = tanh(d / d₀): 0 out of the pile (d = 0), → 1 once d ≫ d₀.

    Args:
        depth: d ≥ 0 (m), any shape.
        gate_depth: d₀ > 0 (m).
    """
    return torch.tanh(depth.clamp(min=0.0) / gate_depth)


class NormalResistanceNet(nn.Module):
    """F_n = F_scale · g(d) · φ(z)  (``form="scaled"``)  or  F_n = F_t · φ(z)  (``form="ratio"``),
    z = Linear(LSTM₂(LSTM₁(x̃)))  (paper §4.3: two LSTM layers, tanh inside the cells, one
    linear layer).

    The ``"ratio"`` form generalises the classical mechanistic F_n = k F_t (the analytical
    baseline) to a history-dependent ratio k(x₀ … x_t) = φ(z_t): it is zero wherever the McKyes
    F_t is (out of the pile), of the right magnitude and shape from the start, and leaves the
    network an O(1) dimensionless quantity to learn, which keeps F_n identifiable when noisy
    motor forces leave little signal about it. ``"scaled"`` is the paper's direct form.

    Physical constraints, each a consequence of the mechanics rather than of the data:

    * **Zero out of the pile.** F_n is a contact force between the teeth and the material: the
      gate g(d) = tanh(d/d₀) of the depth d makes it exactly 0 at d = 0 and smooth (so its
      gradient exists) with d₀ a small fraction of the dipper length (Froude-consistent: it
      scales with the shovel).
    * **Sign (conventions §2).** With F_res = −F_t v̂ + F_n n̂ and n̂ = v̂ rotated +90° (away from the
      bank while the tip climbs the face), the material under the teeth, compressed by the
      dipper's bottom, pushes the dipper out of the face: F_n ≥ 0. ``sign="nonnegative"``
      (default) uses φ = softplus; ``sign="free"`` uses φ = identity for materials/conventions
      where this does not hold.
    * **Scale.** F_scale is the RMS of the McKyes F_t on the training data
      (``Normalisation.resistance_scale``): F_n is of the order of F_t (classically k F_t with
      k ≈ 0.2–1), so the network's output is O(1).

    ``form="ratio+bearing"`` adds a second, F_t-independent channel:
    F_n = F_t · φ(z₀) + P_b · φ(z₁), P_b = ω γ g L_d d (N) the weight of a column of the nominal
    material of the dipper's width and length and the depth d (the bearing pressure γ g d of the
    material under the dipper's bottom on its area ω L_d; bearing capacity grows with the
    overburden γ g d, Terzaghi's q N_q term). The cutting part scales with the McKyes force, the
    bearing part does not: where the material's cohesion differs from the nominal one (F_t
    wrong by tens of per cent), the ratio form carries that error into all of F_n, this form
    only into its first part. Zero out of the pile (F_t = 0 and d = 0 there), ≥ 0 (φ = softplus;
    the form needs ``sign="nonnegative"``).

    Inputs are the normalised x̃ = [ψ, r, ψ̇, ṙ, ψ̈, r̈, d] of the whole sequence; the LSTM is
    causal, so F_n at step t depends on x₀ … x_t only (paper Eq. 6).
    """

    def __init__(
        self,
        in_features: int,
        hidden: int,
        layers: int,
        sign: NormalSign,
        form: NormalForm = "scaled",
    ) -> None:
        super().__init__()
        if sign not in ("nonnegative", "free"):
            raise ValueError(
                f"normal-resistance sign must be 'nonnegative' or 'free', got {sign!r}"
            )
        if form not in NORMAL_FORMS:
            raise ValueError(
                f"normal-resistance form must be one of {', '.join(NORMAL_FORMS)}, got {form!r}"
            )
        if form == "ratio+bearing" and sign != "nonnegative":
            raise ValueError("normal-resistance form 'ratio+bearing' needs sign 'nonnegative'")
        self.sign: NormalSign = sign
        self.form: NormalForm = form
        self.lstm = nn.LSTM(in_features, hidden, num_layers=layers, batch_first=True)
        self.linear = nn.Linear(hidden, 2 if form == "ratio+bearing" else 1)

    def forward(
        self,
        x: Tensor,
        depth: Tensor,
        scale: Tensor,
        gate_depth: float,
        tangential: Tensor,
        bearing: Tensor | None = None,
    ) -> Tensor:
        """F_n (N), ``(B, T)``.

        Args:
            x: ``(B, T, F)`` normalised inputs.
            depth: ``(B, T)`` depth d (m).
            scale: scalar force scale (N) (``"scaled"``).
            gate_depth: d₀ of :func:`depth_gate` (m) (``"scaled"``).
            tangential: ``(B, T)`` the McKyes F_t (N) (``"ratio"``, ``"ratio+bearing"``).
            bearing: ``(B, T)`` P_b = ω γ g L_d d (N) (``"ratio+bearing"`` only).
        """
        h = lstm_outputs(self.lstm, x)  # (B, T, hidden)
        if self.form == "ratio+bearing":
            if bearing is None:
                raise ValueError("the 'ratio+bearing' F_n form needs the bearing force P_b")
            parts = torch.nn.functional.softplus(self.linear(h))  # (B, T, 2): k₀, k₁
            return tangential * parts[..., 0] + bearing * parts[..., 1]
        if self.sign == "nonnegative" and self.form == "ratio" and numpy_path(tangential, h):
            # a short window without a graph: the head in NumPy (same values to float rounding)
            k = softplus_numpy(sequential_numpy(self.linear, h.numpy())[..., 0])
            return torch.from_numpy(tangential.numpy() * k)
        z = self.linear(h).squeeze(-1)  # (B, T)
        shaped = torch.nn.functional.softplus(z) if self.sign == "nonnegative" else z
        if self.form == "ratio":
            return tangential * shaped
        return scale * depth_gate(depth, gate_depth) * shaped
