"""The finite-difference / Savitzky–Golay differentiator: exactness, order, ends, masks."""

from __future__ import annotations

import math

import pytest
import torch

from hpinn.physics.differentiate import derivatives, differentiate, stencil_table

F64 = torch.float64

MODES = [(None, 3), (5, 2), (7, 3), (9, 3)]


def _poly(t: torch.Tensor, coeffs: list[float]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    x = sum(c * t**k for k, c in enumerate(coeffs))
    xd = sum(k * c * t ** (k - 1) for k, c in enumerate(coeffs) if k >= 1)
    xdd = sum(k * (k - 1) * c * t ** (k - 2) for k, c in enumerate(coeffs) if k >= 2)
    return (
        torch.as_tensor(x, dtype=F64),
        torch.as_tensor(xd, dtype=F64) + torch.zeros_like(t),
        torch.as_tensor(xdd, dtype=F64) + torch.zeros_like(t),
    )


@pytest.mark.parametrize(("window", "polyorder"), MODES)
@pytest.mark.parametrize("coeffs", [[2.0], [1.0, -3.0], [0.5, 2.0, -1.5]])
def test_exact_on_quadratics_including_the_ends(
    window: int | None, polyorder: int, coeffs: list[float]
) -> None:
    dt = 0.13
    t = torch.arange(15, dtype=F64) * dt - 0.4
    x, xd, xdd = _poly(t, coeffs)
    d = derivatives(x, dt, dim=0, smooth_window=window, smooth_polyorder=polyorder)
    torch.testing.assert_close(d.first, xd, rtol=0, atol=1e-11)
    torch.testing.assert_close(d.second, xdd, rtol=0, atol=1e-9)


def test_cubic_is_exact_with_a_cubic_filter_and_not_with_plain_differences() -> None:
    dt = 0.1
    t = torch.arange(12, dtype=F64) * dt
    x, xd, _ = _poly(t, [0.0, 0.0, 0.0, 1.0])
    smooth = differentiate(x, dt, dim=0, smooth_window=7, smooth_polyorder=3)
    torch.testing.assert_close(smooth, xd, rtol=0, atol=1e-11)
    plain = differentiate(x, dt, dim=0)
    assert float((plain - xd).abs().max()) > 1e-3  # O(Δt²) error on a cubic


def test_plain_stencils_are_the_documented_ones() -> None:
    torch.testing.assert_close(
        stencil_table(1),
        torch.tensor([[-1.5, 2.0, -0.5], [-0.5, 0.0, 0.5], [0.5, -2.0, 1.5]], dtype=F64),
        rtol=0,
        atol=1e-12,
    )
    torch.testing.assert_close(
        stencil_table(2),
        torch.tensor(
            [[2.0, -5.0, 4.0, -1.0], [1.0, -2.0, 1.0, 0.0], [-1.0, 4.0, -5.0, 2.0]], dtype=F64
        ),
        rtol=0,
        atol=1e-12,
    )


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("window", [None, 7])
def test_second_order_convergence_on_sine_everywhere(order: int, window: int | None) -> None:
    errors = []
    for n in (40, 80, 160, 320):
        t = torch.linspace(0.0, 2.0, n + 1, dtype=F64)
        x = torch.sin(3 * t)
        exact = 3 * torch.cos(3 * t) if order == 1 else -9 * torch.sin(3 * t)
        approx = differentiate(x, 2.0 / n, dim=0, order=order, smooth_window=window)
        errors.append(float((approx - exact).abs().max()))  # max includes both ends
    rates = [math.log2(errors[i] / errors[i + 1]) for i in range(len(errors) - 1)]
    assert min(rates) > 1.8, rates


def test_batched_time_dim_and_per_sequence_dt() -> None:
    dt = torch.tensor([0.1, 0.05, 0.2], dtype=F64)
    t = torch.arange(20, dtype=F64).unsqueeze(0) * dt.unsqueeze(1)  # (3, 20)
    x = torch.stack([t**2, 3 * t], dim=-1)  # (3, 20, 2)
    d1 = differentiate(x, dt, dim=1)
    torch.testing.assert_close(d1, torch.stack([2 * t, torch.full_like(t, 3.0)], -1))
    d2 = differentiate(x, dt, dim=-2, order=2)
    torch.testing.assert_close(d2[..., 0], torch.full_like(t, 2.0), rtol=0, atol=1e-9)
    # time on the last dim of a (2, 3, T) layout
    y = x.permute(2, 0, 1)
    torch.testing.assert_close(differentiate(y, 0.1, dim=2)[0, 0], 2 * t[0])
    with pytest.raises(ValueError, match="dt must be a scalar or have shape"):
        differentiate(x, torch.ones(4, dtype=F64), dim=1)


@pytest.mark.parametrize("window", [None, 5])
@pytest.mark.parametrize("order", [1, 2])
def test_mask_applies_end_stencils_at_each_sequence_end(window: int | None, order: int) -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 12, 2, dtype=F64, generator=g)
    lengths = [12, 8, 6]
    mask = torch.arange(12).unsqueeze(0) < torch.tensor(lengths).unsqueeze(1)
    dt = torch.tensor([0.1, 0.2, 0.3], dtype=F64)
    out = differentiate(x, dt, dim=1, order=order, smooth_window=window, mask=mask)
    for i, n in enumerate(lengths):
        alone = differentiate(x[i, :n], float(dt[i]), dim=0, order=order, smooth_window=window)
        torch.testing.assert_close(out[i, :n], alone)
        assert float(out[i, n:].abs().sum()) == 0.0
    hole = mask.clone()
    hole[0, 3] = False
    with pytest.raises(ValueError, match="prefix"):
        differentiate(x, dt, dim=1, mask=hole)


def test_smoothing_reduces_noise() -> None:
    g = torch.Generator().manual_seed(1)
    dt = 0.1
    t = torch.arange(121, dtype=F64) * dt
    clean = torch.sin(0.5 * t)
    noisy = clean * (1 + 0.05 * (2 * torch.rand(t.shape, dtype=F64, generator=g) - 1))
    exact = 0.5 * torch.cos(0.5 * t)
    plain = (differentiate(noisy, dt, dim=0) - exact).pow(2).mean().sqrt()
    smooth = (differentiate(noisy, dt, dim=0, smooth_window=11) - exact).pow(2).mean().sqrt()
    assert float(smooth) < 0.5 * float(plain)


def test_gradients_flow_and_bad_options_are_named() -> None:
    x = torch.randn(2, 7, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: differentiate(v, 0.1, dim=1, order=2), (x,))
    with pytest.raises(ValueError, match="order"):
        differentiate(x, 0.1, dim=1, order=3)
    with pytest.raises(ValueError, match="smooth_window"):
        differentiate(x, 0.1, dim=1, smooth_window=4)
    with pytest.raises(ValueError, match="smooth_polyorder"):
        differentiate(x, 0.1, dim=1, smooth_window=5, smooth_polyorder=5)
    with pytest.raises(ValueError, match="needs at least 4"):
        differentiate(x[:, :3], 0.1, dim=1, order=2)
    with pytest.raises(ValueError, match="floating"):
        differentiate(torch.arange(5), 0.1, dim=0)
    with pytest.raises(ValueError, match="mask must be a bool tensor"):
        differentiate(x, 0.1, dim=1, mask=torch.ones(2, 6, dtype=torch.bool))


def test_stencils_first_built_under_inference_mode_still_serve_autograd() -> None:
    x = torch.linspace(0.0, 1.0, 40, dtype=torch.float64) ** 3
    with torch.inference_mode():  # first use of this stencil: built and cached here
        differentiate(x, 0.1, dim=0, order=2, smooth_window=13, smooth_polyorder=4)
    y = x.clone().requires_grad_(True)
    differentiate(y, 0.1, dim=0, order=2, smooth_window=13, smooth_polyorder=4).sum().backward()
    assert y.grad is not None and bool(torch.isfinite(y.grad).all())


@pytest.mark.parametrize(
    ("order", "window", "polyorder"),
    [(1, None, 3), (2, None, 3), (0, 5, 2), (1, 5, 2), (0, 21, 3), (1, 21, 3), (2, 21, 3)],
)
@pytest.mark.parametrize("steps", [30, 128, 300])
def test_fast_paths_equal_the_stencil_convolution(
    order: int, window: int | None, polyorder: int, steps: int
) -> None:
    """The shifted-slice taps and the dense operator equal the reference stencil convolution
    on random series (float64), with and without padding."""
    import importlib

    module = importlib.import_module("hpinn.physics.differentiate")
    g = torch.Generator().manual_seed(steps + order)
    x = torch.randn(3, steps, 2, generator=g, dtype=F64)
    dt = torch.tensor([0.1, 0.05, 0.2], dtype=F64)
    lengths = [steps, steps - 7, steps]
    mask = torch.arange(steps) < torch.tensor(lengths).unsqueeze(1)
    st = module._stencils(order, window, polyorder)
    for m in (None, mask):
        if order == 0:
            got = module.smooth(x, dim=1, window=window, polyorder=polyorder, mask=m)
        else:
            got = differentiate(x, dt, dim=1, order=order, smooth_window=window,
                                smooth_polyorder=polyorder, mask=m)  # fmt: skip
        for i, n in enumerate(lengths if m is not None else [steps] * 3):
            ref = module._apply_to_length(x[i : i + 1, :n], st.table, st)[0]
            ref = ref / dt[i] ** order if order else ref
            torch.testing.assert_close(
                got[i, :n], ref, rtol=1e-12, atol=1e-12 * float(ref.abs().max())
            )


@pytest.mark.parametrize(("dtype", "rtol"), [(torch.float64, 1e-13), (torch.float32, 1e-6)])
@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("dt_form", ["float", "scalar tensor", "per sequence"])
def test_short_series_without_a_graph_take_the_numpy_taps_with_the_same_values(
    dtype: torch.dtype, rtol: float, order: int, dt_form: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Plain differences of a short series under inference_mode run in NumPy
    (``_apply_taps_numpy``) and equal the tensor path (NUMPY_MAX_ELEMENTS = 0) to float
    rounding, in x's dtype and shape, for every form of Δt; a Δt of the wrong shape is still
    refused."""
    import importlib

    from hpinn.physics import _tensor

    module = importlib.import_module("hpinn.physics.differentiate")
    g = torch.Generator().manual_seed(order)
    x = torch.randn(3, 40, 2, generator=g, dtype=F64).to(dtype)
    dt: float | torch.Tensor = {
        "float": 0.1,
        "scalar tensor": torch.tensor(0.05, dtype=dtype),
        "per sequence": torch.tensor([0.1, 0.05, 0.2], dtype=dtype),
    }[dt_form]
    taken: list[bool] = []
    original = module._apply_taps_numpy

    def spy(*args: object) -> object:
        taken.append(True)
        return original(*args)

    monkeypatch.setattr(module, "_apply_taps_numpy", spy)
    with torch.inference_mode():
        twin = differentiate(x, dt, dim=1, order=order)
        assert taken == [True]
        monkeypatch.setattr(_tensor, "NUMPY_MAX_ELEMENTS", 0)
        reference = differentiate(x, dt, dim=1, order=order)
        assert taken == [True]  # the reference took the tensor path
        monkeypatch.setattr(_tensor, "NUMPY_MAX_ELEMENTS", 1024)
        with pytest.raises(ValueError, match="dt must be a scalar or have shape"):
            differentiate(x, torch.ones(2, dtype=dtype), dim=1, order=order)
    assert twin.dtype == dtype and twin.shape == x.shape
    scale = float(reference.abs().max())
    torch.testing.assert_close(twin, reference, rtol=rtol, atol=rtol * scale)
