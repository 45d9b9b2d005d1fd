"""Load models of the shovel: DeLaN, extended DeLaN, F_n network, HPINN, losses, baselines.

Every load model (:class:`LoadModel`) is an ``nn.Module`` with a ``kind``, a frozen config
dataclass, normalisation statistics stored as buffers, and

* ``forward(batch, material=None) -> LoadPrediction`` (SI in, SI out; padded steps are 0);
* ``loss(batch) -> LossTerms`` (named scalar terms with ``total``).

Kinds: ``"hpinn"`` (:class:`HPINN`), ``"lstm"`` (:class:`LSTMForceModel`), ``"analytical"``
(:class:`AnalyticalModel`, fitted by ``fit(batch)``), ``"delan"`` (:class:`DeLaNLoadModel`).
:func:`build_model` / :func:`model_config_dict` rebuild a model from a checkpoint manifest.
The generic n-DOF feed-forward :class:`DeLaN` is usable on its own. See docs/architecture.md.
"""

from hpinn.models._analytical import AnalyticalConfig, AnalyticalFit, AnalyticalModel
from hpinn.models._base import LoadModel
from hpinn.models._delan import DeLaN, DeLaNConfig
from hpinn.models._delan_model import DeLaNLoadModel, DeLaNLoadModelConfig
from hpinn.models._extended_delan import (
    ExtendedDeLaN,
    ExtendedDeLaNOutput,
    history_euler_lagrange,
)
from hpinn.models._features import FEATURE_NAMES
from hpinn.models._hpinn import HPINN, HPINNConfig, HPINNOutput
from hpinn.models._lagrangian import LagrangianTerms, euler_lagrange
from hpinn.models._losses import (
    LossTerms,
    energy_loss,
    lagrangian_loss,
    masked_mean,
    supervised_force_loss,
    total_loss,
    weight_regulariser,
)
from hpinn.models._lstm import LSTMConfig, LSTMForceModel
from hpinn.models._normal import NormalResistanceNet, depth_gate
from hpinn.models._normalisation import Normalisation
from hpinn.models._registry import MODEL_CONFIGS, MODEL_FACTORIES, build_model, model_config_dict
from hpinn.models._tangential import LEARNABLE_MATERIAL_FIELDS, TangentialResistance

__all__ = [
    "FEATURE_NAMES",
    "HPINN",
    "LEARNABLE_MATERIAL_FIELDS",
    "MODEL_CONFIGS",
    "MODEL_FACTORIES",
    "AnalyticalConfig",
    "AnalyticalFit",
    "AnalyticalModel",
    "DeLaN",
    "DeLaNConfig",
    "DeLaNLoadModel",
    "DeLaNLoadModelConfig",
    "ExtendedDeLaN",
    "ExtendedDeLaNOutput",
    "HPINNConfig",
    "HPINNOutput",
    "LSTMConfig",
    "LSTMForceModel",
    "LagrangianTerms",
    "LoadModel",
    "LossTerms",
    "NormalResistanceNet",
    "Normalisation",
    "TangentialResistance",
    "build_model",
    "depth_gate",
    "energy_loss",
    "euler_lagrange",
    "history_euler_lagrange",
    "lagrangian_loss",
    "masked_mean",
    "model_config_dict",
    "supervised_force_loss",
    "total_loss",
    "weight_regulariser",
]
