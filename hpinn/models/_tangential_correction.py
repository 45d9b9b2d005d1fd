"""The learned correction of the McKyes F_t (``HPINNConfig.tangential_correction``).

F̃_t = k · F_t^McKyes with k = 1 + b tanh(z_t), z_t = Linear(LSTM(x̃_cut,0 … x̃_cut,t))
(:func:`hpinn.physics.correction.bounded_factor`): a one-layer causal LSTM over the cut
inputs x̃_cut = [ψ̇, ṙ, ψ̈, r̈, d] (normalised; the joint positions are left out, as with
``normal_inputs="cut"``), whose output layer starts at zero so that k = 1 and the model
starts at the McKyes force of the nominal material exactly.
"""

from __future__ import annotations

from torch import Tensor, nn

from hpinn.models._nets import lstm_outputs
from hpinn.physics.correction import bounded_factor

__all__ = ["TangentialCorrectionNet"]


class TangentialCorrectionNet(nn.Module):
    """k(x̃_cut,0 … x̃_cut,t) ∈ (1 − b, 1 + b), ``(B, T)`` (see the module docstring).

    Args:
        in_features: number of input features (the cut inputs).
        hidden: LSTM width.
        bound: b of :func:`hpinn.physics.correction.bounded_factor`, in (0, 1).
    """

    def __init__(self, in_features: int, hidden: int, bound: float) -> None:
        super().__init__()
        if not 0.0 < bound < 1.0:
            raise ValueError(f"TangentialCorrectionNet: bound must be in (0, 1), got {bound}")
        self.bound = bound
        self.lstm = nn.LSTM(in_features, hidden, num_layers=1, batch_first=True)
        self.linear = nn.Linear(hidden, 1)
        nn.init.zeros_(self.linear.weight)  # z = 0, k = 1: the nominal McKyes force
        nn.init.zeros_(self.linear.bias)

    def forward(self, x: Tensor) -> Tensor:
        """k (dimensionless), ``(B, T)``, for the normalised cut inputs ``x`` ``(B, T, F)``."""
        z = self.linear(lstm_outputs(self.lstm, x)).squeeze(-1)  # (B, T)
        return bounded_factor(z, self.bound)
