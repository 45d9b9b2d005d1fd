"""Calibrated intervals on the latent estimates F_t, F_n and m_t (issue 10 §2).

One module (over 400 lines): the perturbations, the conformal calibration and the interval
arithmetic are one method, stored as one manifest record; half its length is documentation.

Method (``"perturbation-conformal"``, docs/model.md "Latent intervals"): for every sample,

    σ(t)  = sqrt( mean_k (ŷ_k(t) − ŷ(t))² )      spread of the latent under K perturbations
                                                 of the configuration the model reads at
                                                 inference (`Perturbation`)
    s(t)  = |y(t) − ŷ(t)| / (σ(t) + f)            nonconformity score, f the latent's floor
    q̂_α   = the ⌈(n + 1) α⌉-th smallest s over n calibration samples      (split conformal)
    [ŷ − q̂_α (σ + f), ŷ + q̂_α (σ + f)]          the α interval (α = 0.9 by default)

so that on data exchangeable with the calibration data the interval covers the truth with
probability ≥ α (Vovk, Gammerman & Shafer 2005; Lei et al. 2018, "Distribution-free
predictive inference for regression", JASA 113:1094, §5.2 locally weighted conformal). The
floor f = c · mean|ŷ| keeps the score finite where σ = 0; c is chosen on the calibration
data from `FLOOR_GRID` for the narrowest mean width. F_t and F_n are calibrated on the samples
in the pile (d > 0); out of the pile they are zero by definition (conventions §1), and so is
their interval. F_t and m_t intervals are clipped at 0 (both are ≥ 0).

The calibration needs the true latents (a simulated file): `calibrate` returns a
`Calibration`, stored in the checkpoint's manifest under ``"uncertainty"``
(`store_calibration`, the ``hpinn calibrate`` command). A checkpoint without it gets no
intervals (`calibration_of` returns None).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, NamedTuple, cast

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.types import LoadPrediction, SequenceBatch

__all__ = [
    "DEFAULT_PERTURBATIONS",
    "FLOOR_GRID",
    "LATENTS",
    "LEVELS",
    "MANIFEST_KEY",
    "MATERIAL_EACH",
    "MATERIAL_PAIR",
    "METHOD",
    "PERTURBATION_SETS",
    "SHOVEL_PERTURBATIONS",
    "Calibration",
    "Interval",
    "Perturbation",
    "batch_intervals",
    "calibrate",
    "calibration_of",
    "concatenate_batches",
    "conformal_quantile",
    "coverage_report",
    "dataset_intervals",
    "sensitivity",
    "window_intervals",
]

FloatArray = npt.NDArray[np.float64]

LATENTS = ("tangential_resistance", "normal_resistance", "loaded_mass")
"""The latents that get intervals."""

MANIFEST_KEY = "uncertainty"
"""The manifest key that holds a `Calibration` (``Manifest.uncertainty``)."""

METHOD = "perturbation-conformal"

LEVELS = (0.5, 0.8, 0.9, 0.95)
"""Nominal levels whose q̂ a calibration stores (0.9 is the default interval)."""

FLOOR_GRID = (0.01, 0.03, 0.1, 0.3, 1.0)
"""Candidate floors c (f = c · mean|ŷ|); the narrowest at the default level is kept."""

_IN_PILE = ("tangential_resistance", "normal_resistance")
_NONNEGATIVE = ("tangential_resistance", "loaded_mass")


class Interval(NamedTuple):
    """A two-sided interval per sample (same unit as the latent: N or kg) at a nominal level."""

    lower: FloatArray
    upper: FloatArray
    level: float = 0.9


@dataclass(frozen=True)
class Perturbation:
    """One configuration the model is run with: the believed shovel and material, altered.

    Attributes:
        name: label (``"masses x0.9"``).
        mass_factor: handle and dipper masses × this.
        sheave_dx: sheave x shifted by this (m).
        material: material field -> relative change (``{"cohesion": -0.4}``: c × 0.6).
    """

    name: str
    mass_factor: float = 1.0
    sheave_dx: float = 0.0
    material: Mapping[str, float] = field(default_factory=dict)

    def apply(
        self, shovel: ShovelConfig, material: MaterialConfig
    ) -> tuple[ShovelConfig, MaterialConfig]:
        """The perturbed (shovel, material)."""
        s = replace(
            shovel,
            handle_mass=shovel.handle_mass * self.mass_factor,
            dipper_mass=shovel.dipper_mass * self.mass_factor,
            sheave_x=shovel.sheave_x + self.sheave_dx,
        )
        changes = {k: getattr(material, k) * (1.0 + v) for k, v in self.material.items()}
        return s, replace(material, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "mass_factor": self.mass_factor,
            "sheave_dx": self.sheave_dx,
            "material": dict(self.material),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Perturbation:
        return cls(
            name=str(data["name"]),
            mass_factor=float(data.get("mass_factor", 1.0)),
            sheave_dx=float(data.get("sheave_dx", 0.0)),
            material={str(k): float(v) for k, v in data.get("material", {}).items()},
        )


_SOFT = {"density": -0.1, "cohesion": -0.4, "internal_friction": -0.1, "external_friction": -0.1}

MATERIAL_PAIR: tuple[Perturbation, ...] = (
    Perturbation("material soft", material=_SOFT),
    Perturbation("material hard", material={k: -v for k, v in _SOFT.items()}),
)
"""Two perturbations of the material, every parameter group at once: density ∓10 %, cohesion
∓40 %, internal and external friction ∓10 % (the study's ``face-true`` differs from ``ore`` by
+11 %, −43 %, +9 %)."""

MATERIAL_EACH: tuple[Perturbation, ...] = (
    Perturbation("density -10%", material={"density": -0.1}),
    Perturbation("density +10%", material={"density": 0.1}),
    Perturbation("cohesion -40%", material={"cohesion": -0.4}),
    Perturbation("cohesion +40%", material={"cohesion": 0.4}),
    Perturbation("friction -10%", material={"internal_friction": -0.1, "external_friction": -0.1}),
    Perturbation("friction +10%", material={"internal_friction": 0.1, "external_friction": 0.1}),
)
"""The same sizes one parameter group at a time (six passes)."""

SHOVEL_PERTURBATIONS: tuple[Perturbation, ...] = (
    Perturbation("masses x0.9", mass_factor=0.9),
    Perturbation("masses x1.1", mass_factor=1.1),
    Perturbation("sheave +0.3 m", sheave_dx=0.3),
    Perturbation("sheave -0.3 m", sheave_dx=-0.3),
)
"""The robustness study's mass and sheave perturbations. They leave the HPINN's latents
unchanged at inference (masses and sheave enter only its rigid-body dynamics and the
motor-force conversion; docs/model.md), so they are in no default set: each would cost a
forward pass and add nothing. Kept for other model kinds (``"each+shovel"``)."""

PERTURBATION_SETS: dict[str, tuple[Perturbation, ...]] = {
    "pair": MATERIAL_PAIR,
    "each": MATERIAL_EACH,
    "each+shovel": MATERIAL_EACH + SHOVEL_PERTURBATIONS,
}
"""Named perturbation sets (``hpinn calibrate --perturbations``)."""

DEFAULT_PERTURBATIONS = MATERIAL_PAIR
"""The default: the material pair, two extra forward passes. Measured against ``"each"``
(docs/results.md): the same coverage per case within a point or two, intervals 0–10 % wider,
a third of the extra passes."""


@dataclass(frozen=True)
class Calibration:
    """A calibrated interval method, as stored in the manifest (``"uncertainty"``).

    Attributes:
        level: the default nominal level of the intervals.
        floors: latent -> floor f (N or kg).
        quantiles: latent -> {level (str) -> q̂}.
        perturbations: the configurations σ is computed from.
        info: what it was calibrated on (data, fingerprint, cycles, samples, coverage).
    """

    level: float
    floors: Mapping[str, float]
    quantiles: Mapping[str, Mapping[str, float]]
    perturbations: tuple[Perturbation, ...] = DEFAULT_PERTURBATIONS
    info: Mapping[str, Any] = field(default_factory=dict)

    def q(self, name: str, level: float | None = None) -> float:
        """q̂ of ``name`` at ``level`` (default: `level`); the level must be calibrated."""
        key = _level_key(self.level if level is None else level)
        table = self.quantiles[name]
        if key not in table:
            raise ValueError(f"level {key} is not calibrated for {name}; calibrated: {list(table)}")
        return float(table[key])

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": METHOD,
            "level": self.level,
            "floors": dict(self.floors),
            "quantiles": {k: dict(v) for k, v in self.quantiles.items()},
            "perturbations": [p.to_dict() for p in self.perturbations],
            "info": dict(self.info),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Calibration:
        if data.get("method") != METHOD:
            raise ValueError(f"unknown uncertainty method {data.get('method')!r}; known: {METHOD}")
        return cls(
            level=float(data["level"]),
            floors={k: float(v) for k, v in data["floors"].items()},
            quantiles={
                k: {str(lv): float(q) for lv, q in v.items()} for k, v in data["quantiles"].items()
            },
            perturbations=tuple(Perturbation.from_dict(p) for p in data["perturbations"]),
            info=dict(data.get("info", {})),
        )


def _level_key(level: float) -> str:
    return f"{level:g}"


def calibration_of(manifest: Any) -> Calibration | None:
    """The manifest's calibration (``Manifest`` or dict), or None for an uncalibrated one."""
    data = manifest.get(MANIFEST_KEY) if isinstance(manifest, Mapping) else manifest.uncertainty
    return None if data is None else Calibration.from_dict(data)


def _base_material(model: nn.Module, material: MaterialConfig | None) -> MaterialConfig:
    if material is not None:
        return material
    tangential = getattr(model, "tangential", None)
    current = getattr(tangential, "current_material", None)
    used: MaterialConfig = current() if callable(current) else cast(Any, model).material
    return used


def _forward(model: nn.Module, batch: SequenceBatch, material: Any) -> LoadPrediction:
    with torch.inference_mode():
        out: LoadPrediction = model(batch, material)
        return out


def _latents(pred: LoadPrediction) -> dict[str, FloatArray]:
    out: dict[str, FloatArray] = {}
    for name in LATENTS:
        value = getattr(pred, name)
        if value is not None:
            out[name] = value.detach().double().cpu().numpy()
    return out


def sensitivity(
    model: nn.Module,
    batch: SequenceBatch,
    nominal: Mapping[str, FloatArray],
    perturbations: Sequence[Perturbation] = DEFAULT_PERTURBATIONS,
    material: MaterialConfig | None = None,
) -> dict[str, FloatArray]:
    """σ(t) per latent, ``(B, T)``: RMS deviation from ``nominal`` over the perturbations.

    Each perturbation runs the model once with its ``shovel`` and ``material`` replaced (a
    shallow copy shares the weights) and the perturbed material passed as the McKyes override.
    """
    base_shovel: ShovelConfig = cast(Any, model).shovel
    base_material = _base_material(model, material)
    total = {name: np.zeros_like(value) for name, value in nominal.items()}
    for p in perturbations:
        shovel, mat = p.apply(base_shovel, base_material)
        clone: Any = copy.copy(model)  # shares parameters and submodules
        clone.shovel = shovel
        clone.material = mat
        out = _latents(_forward(clone, batch, mat))
        for name in total:
            total[name] += (out[name] - nominal[name]) ** 2
    k = max(len(perturbations), 1)
    return {name: np.sqrt(value / k) for name, value in total.items()}


def _scoring_mask(name: str, batch: SequenceBatch) -> npt.NDArray[np.bool_]:
    mask = batch.mask.cpu().numpy()
    if name in _IN_PILE:
        mask = mask & (batch.depth.double().cpu().numpy() > 0)
    return mask


def batch_intervals(
    nominal: Mapping[str, FloatArray],
    sigma: Mapping[str, FloatArray],
    batch: SequenceBatch,
    calibration: Calibration,
    level: float | None = None,
) -> dict[str, Interval]:
    """The ``level`` intervals ``(B, T)`` of every latent in ``nominal`` (module docstring)."""
    depth = batch.depth.double().cpu().numpy()
    out: dict[str, Interval] = {}
    for name, y in nominal.items():
        half = calibration.q(name, level) * (sigma[name] + calibration.floors[name])
        if name in _IN_PILE:
            half = np.where(depth > 0, half, 0.0)
        lower, upper = y - half, y + half
        if name in _NONNEGATIVE:
            lower = np.maximum(lower, 0.0)
        out[name] = Interval(lower, upper, calibration.level if level is None else level)
    return out


def conformal_quantile(scores: npt.ArrayLike, level: float) -> float:
    """The split-conformal quantile: the ⌈(n + 1)·level⌉-th smallest score (inf if n is too
    small for the level)."""
    s = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    n = s.size
    rank = math.ceil((n + 1) * level)
    return float("inf") if rank > n or n == 0 else float(s[rank - 1])


def calibrate(
    model: nn.Module,
    batch: SequenceBatch,
    *,
    level: float = 0.9,
    perturbations: Sequence[Perturbation] = DEFAULT_PERTURBATIONS,
    groups: Sequence[str] | None = None,
    info: Mapping[str, Any] | None = None,
    chunk_size: int = 256,
) -> Calibration:
    """Fit the floors and q̂ on a batch with the true latents (synthetic data).

    Args:
        groups: optional label per cycle (e.g. the file a cycle came from: one simulated
            case each). Given, q̂ is the largest of the groups' own conformal quantiles, so
            that each group is covered at the level (group-conditional, "Mondrian"
            calibration; wider in the easy groups); None pools every sample (marginal).

    Raises:
        ValueError: the batch has no true latents, or the model estimates none, or
            ``groups`` has not one label per cycle.
    """
    if groups is not None and len(groups) != batch.batch_size:
        raise ValueError(f"groups has {len(groups)} labels for {batch.batch_size} cycles")
    nominal, sigma = _nominal_and_sigma(model, batch, perturbations, None, chunk_size)
    if not nominal:
        raise ValueError("the model estimates no latents (F_t, F_n, m_t): nothing to calibrate")
    labels = np.asarray(groups if groups is not None else [""] * batch.batch_size, dtype=object)
    label_grid = np.broadcast_to(labels[:, None], batch.mask.shape)
    floors: dict[str, float] = {}
    quantiles: dict[str, dict[str, float]] = {}
    samples: dict[str, int] = {}
    for name, y_hat in nominal.items():
        truth = getattr(batch, name)
        if truth is None:
            raise ValueError(
                f"the data has no true {name}: calibration needs a file with the true latents "
                "(a simulated one: `hpinn simulate`); measured data cannot calibrate"
            )
        m = _scoring_mask(name, batch)
        err = np.abs(truth.double().cpu().numpy() - y_hat)[m]
        sig = sigma[name][m]
        lab = label_grid[m]
        scale = float(np.mean(np.abs(y_hat[m]))) or 1.0
        best: tuple[float, float, float] | None = None  # (mean width, floor, q̂)
        for c in FLOOR_GRID:
            q = _grouped_quantile(err / (sig + c * scale), lab, level)
            width = 2.0 * q * float(np.mean(sig + c * scale))
            if best is None or width < best[0]:
                best = (width, c * scale, q)
        assert best is not None
        floors[name] = best[1]
        scores = err / (sig + best[1])
        quantiles[name] = {
            _level_key(lv): _grouped_quantile(scores, lab, lv) for lv in sorted({*LEVELS, level})
        }
        samples[name] = int(m.sum())
    return Calibration(
        level=level,
        floors=floors,
        quantiles=quantiles,
        perturbations=tuple(perturbations),
        info={
            **(info or {}),
            "cycles": int(batch.batch_size),
            "samples": samples,
            "groups": sorted({str(g) for g in labels}) if groups else None,
        },
    )


def _grouped_quantile(scores: FloatArray, labels: npt.NDArray[Any], level: float) -> float:
    """`conformal_quantile` of the scores, the largest over the label groups."""
    return max(conformal_quantile(scores[labels == g], level) for g in np.unique(labels))


def _nominal_and_sigma(
    model: nn.Module,
    batch: SequenceBatch,
    perturbations: Sequence[Perturbation],
    material: MaterialConfig | None,
    chunk_size: int,
) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
    nominal: dict[str, list[FloatArray]] = {}
    sigma: dict[str, list[FloatArray]] = {}
    for start in range(0, batch.batch_size, chunk_size):
        sub = batch.select(slice(start, start + chunk_size))
        y = _latents(_forward(model, sub, material))
        s = sensitivity(model, sub, y, perturbations, material)
        for name in y:
            nominal.setdefault(name, []).append(y[name])
            sigma.setdefault(name, []).append(s[name])
    return (
        {k: np.concatenate(v) for k, v in nominal.items()},
        {k: np.concatenate(v) for k, v in sigma.items()},
    )


def dataset_intervals(
    model: nn.Module,
    batch: SequenceBatch,
    calibration: Calibration,
    *,
    material: MaterialConfig | None = None,
    level: float | None = None,
    chunk_size: int = 256,
) -> dict[str, Interval]:
    """Nominal pass + σ + intervals ``(B, T)`` for a whole batch (``hpinn predict``)."""
    nominal, sigma = _nominal_and_sigma(
        model, batch, calibration.perturbations, material, chunk_size
    )
    return batch_intervals(nominal, sigma, batch, calibration, level)


def coverage_report(
    intervals: Mapping[str, Interval], batch: SequenceBatch
) -> dict[str, dict[str, float]]:
    """Per latent with a truth in ``batch``: coverage (share of scored samples inside) and
    mean width (on the scored samples: in the pile for F_t and F_n, all for m_t)."""
    out: dict[str, dict[str, float]] = {}
    for name, iv in intervals.items():
        truth = getattr(batch, name)
        if truth is None:
            continue
        m = _scoring_mask(name, batch)
        y = truth.double().cpu().numpy()[m]
        lo, hi = iv.lower[m], iv.upper[m]
        out[name] = {
            "coverage": float(np.mean((y >= lo) & (y <= hi))),
            "mean_width": float(np.mean(hi - lo)),
            "samples": int(m.sum()),
        }
    return out


def window_intervals(
    model: nn.Module,
    batch: SequenceBatch,
    predictions: Sequence[Any],
    calibration: Calibration,
    *,
    material: MaterialConfig | None = None,
    level: float | None = None,
) -> list[dict[str, Interval]]:
    """Per window, the intervals of its latents (`hpinn.inference.Predictor.predict_intervals`).

    Args:
        model: the predictor's model.
        batch: the padded batch of the windows (``hpinn.inference``'s).
        predictions: the nominal `WindowPrediction` of each window (not recomputed).
        calibration, material, level: as in `batch_intervals`.
    """
    b, t = batch.mask.shape
    nominal: dict[str, FloatArray] = {}
    for name in LATENTS:
        values = [getattr(p, name) for p in predictions]
        if any(v is None for v in values):
            continue
        grid = np.zeros((b, t))
        for i, v in enumerate(values):
            grid[i, : v.shape[0]] = v
        nominal[name] = grid
    if not nominal:
        return [{} for _ in predictions]
    sigma = sensitivity(model, batch, nominal, calibration.perturbations, material)
    ivs = batch_intervals(nominal, sigma, batch, calibration, level)
    out: list[dict[str, Interval]] = []
    for i, p in enumerate(predictions):
        n = p.hoist_force.shape[0]
        out.append(
            {
                k: Interval(v.lower[i, :n].copy(), v.upper[i, :n].copy(), v.level)
                for k, v in ivs.items()
            }
        )
    return out


def concatenate_batches(batches: Sequence[SequenceBatch]) -> SequenceBatch:
    """The rows of several batches in one (padded to the longest, the last sample repeated,
    as `hpinn.data.batching.padded_batch` pads); a field absent in any batch is dropped."""
    if not batches:
        raise ValueError("concatenate_batches needs at least one batch")
    t = max(b.mask.shape[1] for b in batches)

    def pad(x: torch.Tensor, fill_last: bool) -> torch.Tensor:
        extra = t - x.shape[1]
        if extra == 0:
            return x
        tail = x[:, -1:].expand(x.shape[0], extra, *x.shape[2:])
        return torch.cat([x, tail if fill_last else torch.zeros_like(tail)], dim=1)

    kwargs: dict[str, Any] = {}
    for f in fields(SequenceBatch):
        values = [getattr(b, f.name) for b in batches]
        if f.name == "cycle_ids":
            kwargs[f.name] = tuple(c for v in values for c in v)
        elif f.name == "dt":
            kwargs[f.name] = torch.cat(values)
        elif any(v is None for v in values):
            kwargs[f.name] = None
        else:
            kwargs[f.name] = torch.cat([pad(v, f.name != "mask") for v in values])
    return SequenceBatch(**kwargs)
