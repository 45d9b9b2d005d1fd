"""Small network building blocks with exact input Jacobians.

The Lagrangian models need ∂H/∂q and ∂V/∂q, the derivatives of network outputs with respect
to a few of their inputs. Instead of calling ``torch.autograd.grad`` (which needs a graph, fails
under ``torch.inference_mode`` and needs ``create_graph`` to be trained through), the
:class:`JacobianMLP` propagates the Jacobian forward through its layers, as Lutter et al. do in
the DeLaN reference::

    z₁ = W₁ x + b₁,            J₁ = W₁[:, wrt]                       (h, n)
    a_k = σ(z_k),              J_k ← σ'(z_k) ⊙ J_k
    z_{k+1} = W_{k+1} a_k + b, J_{k+1} = W_{k+1} J_k
    y = W_out a_K + b_out,     ∂y/∂x[wrt] = W_out J_K                  (out, n)

This is exact (not a finite difference), fully batched, costs ``n`` extra matrix products per
layer, works in float32 and float64, and is differentiable with respect to the weights, so a
loss on ∂y/∂x trains the network with ordinary backpropagation.
"""

from __future__ import annotations

import weakref
from typing import Literal, NamedTuple, cast

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

__all__ = [
    "Activation",
    "JacobianMLP",
    "MLPOutput",
    "lower_triangular",
    "lstm_outputs",
    "sequential_numpy",
    "softplus_numpy",
]

Activation = Literal["tanh", "softplus"]


class MLPOutput(NamedTuple):
    """Output of :class:`JacobianMLP`.

    Attributes:
        value: ``(..., out)`` the network output y.
        jacobian: ``(..., out, n)`` ∂y/∂x restricted to the ``wrt`` input columns.
    """

    value: Tensor
    jacobian: Tensor


def _activate(z: Tensor, activation: Activation) -> tuple[Tensor, Tensor]:
    """Return ``(σ(z), σ'(z))`` for the named activation."""
    if activation == "tanh":
        a = torch.tanh(z)
        return a, 1.0 - a * a
    if activation == "softplus":
        return torch.nn.functional.softplus(z), torch.sigmoid(z)
    raise ValueError(f"activation must be 'tanh' or 'softplus', got {activation!r}")


def _right_matmul(x: Tensor, w: Tensor) -> Tensor:
    """``x @ w`` for ``x`` ``(..., k)`` and ``w`` ``(k, m)`` as one flat GEMM (faster on CPU than
    the broadcast batched matmul)."""
    return (x.reshape(-1, x.shape[-1]) @ w).reshape(*x.shape[:-1], w.shape[-1])


class JacobianMLP(nn.Module):
    """Feed-forward network that also returns its Jacobian w.r.t. selected inputs.

    Args:
        in_features: number of input features.
        hidden: width of every hidden layer.
        layers: number of hidden layers (≥ 1).
        out_features: number of outputs.
        wrt: indices of the input columns the Jacobian is taken with respect to.
        activation: hidden non-linearity, ``"tanh"`` or ``"softplus"``.
    """

    def __init__(
        self,
        in_features: int,
        hidden: int,
        layers: int,
        out_features: int,
        wrt: tuple[int, ...],
        activation: Activation,
    ) -> None:
        super().__init__()
        if layers < 1:
            raise ValueError(f"JacobianMLP layers must be >= 1, got {layers}")
        if not wrt or any(i < 0 or i >= in_features for i in wrt):
            raise ValueError(
                f"JacobianMLP wrt must be non-empty indices in [0, {in_features}), got {wrt}"
            )
        _activate(torch.zeros(1), activation)  # validates the name early
        self.activation: Activation = activation
        self.hidden_layers = nn.ModuleList(
            [nn.Linear(in_features if k == 0 else hidden, hidden) for k in range(layers)]
        )
        self.output_layer = nn.Linear(hidden, out_features)
        self.wrt_index: Tensor
        self.register_buffer("wrt_index", torch.tensor(wrt, dtype=torch.long), persistent=False)

    def forward(self, x: Tensor) -> MLPOutput:
        """Evaluate y(x) and ∂y/∂x[wrt] for ``x`` of shape ``(..., in_features)``."""
        layers = [cast(nn.Linear, layer) for layer in self.hidden_layers]
        first = layers[0]
        z = first(x)  # (..., h)
        a, da = _activate(z, self.activation)
        # The Jacobian is carried transposed, Jᵀ (..., n, h), so each layer is ONE matrix
        # product (..., n, h) @ (h, h) instead of a batch of small ones.
        jac_t = first.weight.index_select(1, self.wrt_index).T * da.unsqueeze(-2)
        for layer in layers[1:]:
            z = layer(a)
            a, da = _activate(z, self.activation)
            jac_t = _right_matmul(jac_t, layer.weight.T) * da.unsqueeze(-2)
        value = self.output_layer(a)  # (..., out)
        jac_t = _right_matmul(jac_t, self.output_layer.weight.T)  # (..., n, out)
        jacobian = jac_t.transpose(-1, -2)  # (..., out, n)
        return MLPOutput(value, jacobian)


def lower_triangular(
    raw: Tensor, raw_jacobian: Tensor, n: int, diagonal_shift: float
) -> tuple[Tensor, Tensor]:
    """Assemble the Cholesky factor L of a DeLaN mass matrix and its derivative.

    The first ``n`` raw outputs are the diagonal, made positive by
    ``L_ii = softplus(l_i) + diagonal_shift``; the remaining ``n(n−1)/2`` fill the strict lower
    triangle row by row (``torch.tril_indices`` order).

    Args:
        raw: ``(..., n + n(n−1)/2)`` raw network outputs.
        raw_jacobian: ``(..., n + n(n−1)/2, m)`` their derivatives w.r.t. m inputs.
        n: matrix size.
        diagonal_shift: ε > 0 added to the softplus diagonal, so L is invertible.

    Returns:
        ``(L, ∂L)`` with shapes ``(..., n, n)`` and ``(..., n, n, m)``.
    """
    n_off = n * (n - 1) // 2
    if raw.shape[-1] != n + n_off:
        raise ValueError(f"raw must have {n + n_off} entries for n={n}, got {raw.shape[-1]}")
    diag_raw, off = raw[..., :n], raw[..., n:]
    diag = torch.nn.functional.softplus(diag_raw) + diagonal_shift
    ddiag = torch.sigmoid(diag_raw).unsqueeze(-1) * raw_jacobian[..., :n, :]  # (..., n, m)
    entries = torch.cat([diag, off], dim=-1)  # (..., n + n_off)
    dentries = torch.cat([ddiag, raw_jacobian[..., n:, :]], dim=-2)  # (..., n + n_off, m)
    # Placement matrix P (n*n, n + n_off): vec(L) = P @ entries.
    rows, cols = torch.tril_indices(n, n, -1)
    place = torch.zeros(n * n, n + n_off, dtype=raw.dtype, device=raw.device)
    idx = torch.arange(n, device=raw.device)
    place[idx * n + idx, idx] = 1.0
    place[rows * n + cols, n + torch.arange(n_off, device=raw.device)] = 1.0
    L = torch.matmul(entries, place.T).reshape(*raw.shape[:-1], n, n)
    dL = torch.matmul(place, dentries).reshape(*raw.shape[:-1], n, n, raw_jacobian.shape[-1])
    return L, dL


def lstm_outputs(lstm: nn.LSTM, x: Tensor) -> Tensor:
    """``lstm(x)[0]``, the last layer's h_t of every step from a zero state, ``(B, T, hidden)``.

    The same call of the fused kernel (``torch.lstm`` with the module's own weights, dropout and
    mode) without ``nn.LSTM.forward``'s per-call argument checks and state allocation, which
    cost about as much as a whole layer of a short window. For the models' batch-first,
    unidirectional LSTMs without projections only.
    """
    if not lstm.batch_first or lstm.bidirectional or lstm.proj_size:
        raise ValueError("lstm_outputs: needs a batch-first, unidirectional LSTM without proj_size")
    weights = cast(list[Tensor], lstm._flat_weights)  # every entry set: no projections
    if _onednn_layers(lstm, x, weights):
        # what torch.lstm runs here (its oneDNN path, one aten.mkldnn_rnn_layer per layer; the
        # same output bit for bit), without its per-call dispatch, state stacking and copies
        zero = x.new_zeros(x.shape[0], lstm.hidden_size)
        seq = x.transpose(0, 1).contiguous()  # (T, B, F): time-major, as torch.lstm runs it
        step = 4 if lstm.bias else 2
        for layer in range(lstm.num_layers):
            w = weights[layer * step : (layer + 1) * step]
            w_ih, w_hh = w[0], w[1]
            b_ih, b_hh = (w[2], w[3]) if lstm.bias else (zero.new_zeros(0), zero.new_zeros(0))
            seq = torch.ops.aten.mkldnn_rnn_layer(
                seq, w_ih, w_hh, b_ih, b_hh, zero, zero, False, [], 2, lstm.hidden_size, 1,
                lstm.bias, False, False, False,
            )[0]  # fmt: skip
        return seq.transpose(0, 1)
    state = x.new_zeros(lstm.num_layers, x.shape[0], lstm.hidden_size)
    out: Tensor = torch.lstm(
        x, (state, state), weights, lstm.bias, lstm.num_layers,
        float(lstm.dropout), lstm.training, False, True,
    )[0]  # fmt: skip
    return out


_MKLDNN_BUILT: bool = bool(torch.backends.mkldnn.is_available())  # type: ignore[no-untyped-call]


def _onednn_layers(lstm: nn.LSTM, x: Tensor, weights: list[Tensor]) -> bool:
    """Whether :func:`lstm_outputs` may call oneDNN's LSTM layer itself: inference (no graph,
    eval mode, no dropout), float32 on the CPU, and oneDNN enabled — where ``torch.lstm``
    itself takes that path (``use_mkldnn`` of ATen's RNN.cpp)."""
    return (
        not torch.is_grad_enabled()
        and not lstm.training
        and x.dtype == torch.float32
        and x.device.type == "cpu"
        and x.numel() > 0
        and _MKLDNN_BUILT
        and torch._C._get_mkldnn_enabled()
        and weights[0].dtype == torch.float32  # an nn.LSTM's weights share dtype and device
        and weights[0].device.type == "cpu"
    )


def sequential_numpy(net: nn.Module, x: npt.NDArray[np.floating]) -> npt.NDArray[np.floating]:
    """``net(x)`` of an ``nn.Linear`` (or an ``nn.Sequential`` of ``nn.Linear`` and ``nn.Tanh``)
    on a NumPy array ``(..., in)``, in the weights' dtype: y = x Wᵀ + b per layer, as
    ``torch.nn.functional.linear`` computes it, to float rounding. For the inference-only
    NumPy path of short windows (:func:`hpinn.physics._tensor.numpy_path`: no graph, CPU), where
    each module call and tensor operation costs more than its arithmetic.

    Raises:
        TypeError: a module other than ``nn.Linear`` or ``nn.Tanh``.
    """
    layers = list(net) if isinstance(net, nn.Sequential) else [net]
    a = x
    for layer in layers:
        if isinstance(layer, nn.Linear):
            weight_t, bias = _numpy_weights(layer)
            a = a @ weight_t
            if bias is not None:
                a += bias
        elif isinstance(layer, nn.Tanh):
            np.tanh(a, out=a)
        else:
            raise TypeError(f"sequential_numpy: no NumPy form of {type(layer).__name__}")
    return a


_CachedWeights = tuple[
    Tensor, Tensor | None, tuple[int, int | None],
    npt.NDArray[np.floating], npt.NDArray[np.floating] | None,
]  # fmt: skip
_NUMPY_WEIGHTS: weakref.WeakKeyDictionary[nn.Linear, _CachedWeights] = weakref.WeakKeyDictionary()


def _numpy_weights(
    layer: nn.Linear,
) -> tuple[npt.NDArray[np.floating], npt.NDArray[np.floating] | None]:
    """Wᵀ (contiguous: a third cheaper to multiply by than the transposed view) and b of
    ``layer`` as NumPy copies, cached while weight and bias are the same tensors at the same
    versions (an in-place change — an optimiser step, ``load_state_dict`` — bumps a version;
    ``.to`` makes new tensors)."""
    weight, bias = layer.weight, layer.bias
    if weight.is_inference() or (bias is not None and bias.is_inference()):
        # built under inference_mode: no version counter to tell a change, so no cache
        return weight.detach().numpy().T, None if bias is None else bias.detach().numpy()
    versions = (weight._version, None if bias is None else bias._version)
    cached = _NUMPY_WEIGHTS.get(layer)
    if cached is not None and cached[0] is weight and cached[1] is bias and cached[2] == versions:
        return cached[3], cached[4]
    weight_t = np.ascontiguousarray(weight.detach().numpy().T)
    bias_np = None if bias is None else bias.detach().numpy().copy()
    _NUMPY_WEIGHTS[layer] = (weight, bias, versions, weight_t, bias_np)
    return weight_t, bias_np


def softplus_numpy(x: npt.NDArray[np.floating]) -> npt.NDArray[np.floating]:
    """softplus(x) = log(1 + eˣ) in x's dtype, ``torch.nn.functional.softplus`` to float
    rounding (its x > 20 branch returns x; so does log(eˣ + 1) there, to float32 rounding)."""
    return np.logaddexp(x.dtype.type(0.0), x)
