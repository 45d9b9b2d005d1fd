"""Calibrated intervals on the latent estimates F_t, F_n and m_t (issue 10 §2).

One module (over 400 lines): the perturbations, the two sensitivities, the conformal
calibration and the interval arithmetic are one method, stored as one manifest record; half
its length is documentation.

Method (``"perturbation-residual-conformal"``, docs/model.md "Latent intervals"): for every
sample t of a window,

    σ(t)  = sqrt( mean_k (ŷ_k(t) − ŷ(t))² )      spread of the latent under K perturbations
                                                 of the configuration the model reads at
                                                 inference (`Perturbation`)
    ρ(t)  = | Σ_k α_k (ŷ_k(t) − ŷ(t)) |           the latent shift the window's measured motor
                                                 forces point at: α is the ridge fit of the
                                                 motor-force residual on the K passes'
                                                 motor-force changes (`residual_sensitivity`)
    u(t)  = f + a σ(t) + b ρ(t)                  normaliser of the latent (f its floor)
    s(t)  = |y(t) − ŷ(t)| / u(t)                  nonconformity score
    q̂_α   = the ⌈(n + 1) α⌉-th smallest s over n calibration samples      (split conformal)
    [ŷ − q̂_α u, ŷ + q̂_α u]                      the α interval (α = 0.9 by default)

so that on data exchangeable with the calibration data the interval covers the truth with
probability ≥ α (Vovk, Gammerman & Shafer 2005; Lei et al. 2018, "Distribution-free
predictive inference for regression", JASA 113:1094, §5.2 locally weighted conformal),
whatever f, a and b are. They are chosen per latent on the calibration data from
`FLOOR_GRID` (f = c · mean|ŷ|), `SIGMA_GRID` and `RESIDUAL_GRID` for the narrowest mean width
at the level: a latent whose error σ does not follow (F_t, exact when the material is right)
can take a = 0 and a small floor; b > 0 only where ρ follows the error. Windows without
measured motor forces have no ρ: they use a second calibration fitted with b = 0
(`Calibration.unmeasured`). F_t and F_n are calibrated on the samples in the pile (d > 0);
out of the pile they are zero by definition (conventions §1), and so is their interval. F_t
and m_t intervals are clipped at 0 (both are ≥ 0).

Per file (one shovel: ``hpinn predict``, ``hpinn evaluate``), a second normaliser serves
the windows: ρ from the residual fitted over blocks of `DEFAULT_BLOCK_WINDOWS` consecutive
windows (`residual_fit` with `window_blocks`), where a wrong material's bias adds up and the
noise averages out, calibrated the same way on calibration files cut into the same blocks
(`Calibration.dataset`, perturbations `DATASET_PERTURBATIONS`); one window at 10 % noise
cannot show a wrong material, a block of 40 can (docs/results.md). There the block fit
decides a case type rather than a width: the file's statistic Z (`case_statistic`, the
fitted latent shift over its noise-only sd, averaged over the file's blocks) against a gate
placed in the calibration files' gap (`case_split`) picks a "quiet" or a "biased" type, each
with its own floor, σ weight and q̂ (`Calibration.gates`, `Calibration.biased`): the right
material's exact F_t and the wrong material's shared bias then each get an interval of
their own size. A single window cannot see the bias; `Predictor(..., one_shovel=True)`
treats a call's windows as one file, and a shovel that streams its windows one call at a
time gets the same blocks from its history (`hpinn.case_history.CaseHistory`,
``Predictor.predict(..., histories=...)``, the API's ``shovel_id``): each measured window
adds its `ResidualStats` to its shovel's block in progress, and once the shovel has one
whole block its windows get the case type of its Z (`fit_blocks`, `block_z2` and
`case_statistic`: this module's arithmetic, shared by both paths). Without a history, or
before its first block, single windows keep the per-window calibration.

The calibration needs the true latents (a simulated file): `calibrate` returns a
`Calibration`, stored in the checkpoint's manifest under ``"uncertainty"``
(`hpinn.checkpoint.set_uncertainty`, the ``hpinn calibrate`` command). A checkpoint without
it gets no intervals (`calibration_of` returns None). Records of the first method
(``"perturbation-conformal"``: u = f + σ) still load and give the intervals they gave.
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
    "CASE_MIN_BLOCKS",
    "CASE_SPLIT_RATIO",
    "CASE_Z_MIN",
    "DATASET_PERTURBATIONS",
    "DEFAULT_BLOCK_WINDOWS",
    "DEFAULT_PERTURBATIONS",
    "FLOOR_GRID",
    "LATENTS",
    "LEGACY_METHODS",
    "LEVELS",
    "MANIFEST_KEY",
    "MATERIAL_EACH",
    "MATERIAL_PAIR",
    "METHOD",
    "PERTURBATION_SETS",
    "RESIDUAL_GRID",
    "RESIDUAL_PRIOR",
    "RIGID_DIRECTIONS",
    "SHOVEL_PERTURBATIONS",
    "SIGMA_GRID",
    "Calibration",
    "CaseType",
    "DatasetIntervals",
    "Interval",
    "Perturbation",
    "ResidualFit",
    "ResidualStats",
    "Scale",
    "Sensitivities",
    "batch_intervals",
    "block_z2",
    "calibrate",
    "calibration_of",
    "case_split",
    "case_statistic",
    "concatenate_batches",
    "conformal_quantile",
    "coverage_report",
    "dataset_intervals",
    "dataset_report",
    "dataset_sensitivities",
    "file_intervals",
    "fit_blocks",
    "latent_grams",
    "latent_interval",
    "residual_fit",
    "residual_sensitivity",
    "residual_stats",
    "sensitivity",
    "typed_half",
    "window_blocks",
    "window_intervals",
]

FloatArray = npt.NDArray[np.float64]

LATENTS = ("tangential_resistance", "normal_resistance", "loaded_mass")
"""The latents that get intervals."""

MANIFEST_KEY = "uncertainty"
"""The manifest key that holds a `Calibration` (``Manifest.uncertainty``)."""

METHOD = "perturbation-residual-conformal"
"""The method a new calibration record names."""

LEGACY_METHODS = ("perturbation-conformal",)
"""Earlier methods whose records still load (u = f + σ, no residual term)."""

LEVELS = (0.5, 0.8, 0.9, 0.95)
"""Nominal levels whose q̂ a calibration stores (0.9 is the default interval)."""

FLOOR_GRID = (1e-4, 3e-4, 1e-3, 3e-3, 0.01, 0.03, 0.1, 0.3, 1.0)
"""Candidate floors c (f = c · mean|ŷ|). The first method's grid started at 0.01: a floor of
1 % of the mean F_t is ~100 times the F_t error where the material is right."""

SIGMA_GRID = (0.0, 1.0)
"""Candidate weights a of σ (q̂ absorbs a common scale, so 0 and 1 span the choice together
with the floor and b)."""

RESIDUAL_GRID = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
"""Candidate weights b of ρ (relative to a and the floor)."""

DEFAULT_BLOCK_WINDOWS = 40
"""Windows per block of the dataset calibration's residual fit (`Calibration.dataset`):
measured at 10 % noise, 160 calibration and 160 test cycles per case, two test seeds
(docs/results.md, "Second round"): blocks of 10 and 20 leave a wrong material's F_t at
0.79–0.84 in some case, blocks of 40 at 0.88 or more. A file needs at least 40 cycles;
a shorter one gets the per-window intervals."""

CASE_SPLIT_RATIO = 1.5
"""The dataset calibration splits its cases into a quiet and a biased type where two
consecutive case statistics Z (sorted) differ by at least this factor (the largest such gap;
`calibrate`). Measured on files of 160 cycles at 10 % noise, blocks of 40
(``benchmarks/case_statistic.py``, docs/results.md): F_t's Z 0.8–2.8 with the right material,
4.0–6.0 with the wrong one (m_t: ≤ 2.8 and ≥ 6.6). Cases whose Z differ by less are one
type."""

CASE_Z_MIN = 2.0
"""The smallest Z a biased case type can start at (`case_split`): under noise alone Z ≈ 1,
and ratios between small Z (0.6 and 1.3, say) are noise, not a type."""

CASE_MIN_BLOCKS = 4
"""Blocks every calibration case needs for the case types (`calibrate`): Z of one block
overlaps between the materials (measured, blocks of 40 at 10 % noise: right 0.1–3.5, wrong
2.9–6.9), the mean over 4 blocks does not (right ≤ 2.8, wrong ≥ 3.9; docs/results.md), and
the gate is placed on the calibration cases' Z."""

_NOISE_ITERATIONS = 3
"""Fits of `residual_sensitivity`: the first scales the noise by the raw residual, each next
by the residual the previous fit leaves (a rigid-body misfit is not noise)."""

RESIDUAL_PRIOR = 1.0
"""Prior standard deviation of the residual fit's coefficients α_k, in units of each
perturbation (`residual_sensitivity`)."""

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
motor-force conversion; docs/model.md): they add nothing to σ, but their motor-force changes
are the nuisance directions of ρ (`RIGID_DIRECTIONS`, ``"each+rigid"``); all four:
``"each+shovel"``."""

RIGID_DIRECTIONS: tuple[Perturbation, ...] = (SHOVEL_PERTURBATIONS[1], SHOVEL_PERTURBATIONS[2])
"""One mass and one sheave perturbation: no latent moves, but their motor-force changes are
the nuisance directions of `residual_sensitivity` that absorb a rigid-body misfit (the ±
pairs of `SHOVEL_PERTURBATIONS` add nothing a linear fit needs)."""

PERTURBATION_SETS: dict[str, tuple[Perturbation, ...]] = {
    "pair": MATERIAL_PAIR,
    "each": MATERIAL_EACH,
    "each+rigid": MATERIAL_EACH + RIGID_DIRECTIONS,
    "each+shovel": MATERIAL_EACH + SHOVEL_PERTURBATIONS,
}
"""Named perturbation sets (``hpinn calibrate --perturbations``)."""

DEFAULT_PERTURBATIONS = MATERIAL_PAIR
"""The default: the material pair, two extra forward passes. Measured against
``"each+rigid"`` at 10 % noise (docs/results.md): per case 0.974 / 0.953 / 0.951 against
0.967 / 0.930 / 0.944 all-case coverage (F_t / F_n / m_t), for a quarter of the extra
passes; at lower noise ``"each+rigid"`` is the set whose ρ follows a wrong material."""

DATASET_PERTURBATIONS = PERTURBATION_SETS["each+rigid"]
"""The default perturbations of the dataset calibration (`Calibration.dataset`): its block
fit needs directions that represent a wrong material (one group at a time: the pair cannot
represent ``face-true``) and absorb a rigid-body misfit (measured, docs/results.md)."""


@dataclass(frozen=True)
class Calibration:
    """A calibrated interval method, as stored in the manifest (``"uncertainty"``).

    The normaliser of latent ``name`` is u = floor + a·σ + b·ρ (module docstring), with
    ``floors[name]``, a = ``sigma_weights.get(name, 1)`` and b = ``residual_weights.get(name,
    0)``; its interval ŷ ± q̂ u. These are the figures for windows **with** measured motor
    forces; `unmeasured` holds those for windows without (b = 0, its own floor, a and q̂).

    Attributes:
        level: the default nominal level of the intervals.
        floors: latent -> floor f (N or kg).
        quantiles: latent -> {level (str) -> q̂}.
        perturbations: the configurations σ (and the directions of ρ) are computed from.
        info: what it was calibrated on (data, fingerprint, cycles, samples, coverage).
        sigma_weights: latent -> a, the weight of σ (absent: 1).
        residual_weights: latent -> b, the weight of ρ (absent: 0, no residual term).
        unmeasured: the calibration used where a window has no measured motor forces (its
            residual weights are 0); None: this one with ρ = 0, allowed only when every
            residual weight is 0 (a calibration of the first method, ``"perturbation-conformal"``).
        block_windows: the windows whose residual is fitted together (1: each window alone,
            the per-window calibration; n > 1: ρ from blocks of n consecutive windows of one
            dataset, `residual_fit`).
        dataset: the calibration used for the windows of a dataset (one shovel) fitted in
            blocks (its own ``block_windows`` > 1, `dataset_intervals`); None: none (a
            calibration of an earlier version, or one where the blocks did not help).
        gates: on a dataset calibration, latent -> threshold z₀ of the case statistic Z
            (`case_statistic`): a case (file) with Z > z₀ is of the "biased" type and takes
            `biased`'s floor, a and q̂ for that latent, one with Z ≤ z₀ this calibration's
            (the "quiet" type); absent: one type (records before the case types).
        biased: the scales (floor, a, q̂; no residual term) of the biased case type, for the
            latents in ``gates``.

    Raises:
        ValueError: a residual weight is not 0 but `unmeasured` is None, or `unmeasured` has
            a residual weight itself, or a gated latent has no biased scale.
    """

    level: float
    floors: Mapping[str, float]
    quantiles: Mapping[str, Mapping[str, float]]
    perturbations: tuple[Perturbation, ...] = DEFAULT_PERTURBATIONS
    info: Mapping[str, Any] = field(default_factory=dict)
    sigma_weights: Mapping[str, float] = field(default_factory=dict)
    residual_weights: Mapping[str, float] = field(default_factory=dict)
    unmeasured: Calibration | None = None
    block_windows: int = 1
    dataset: Calibration | None = None
    gates: Mapping[str, float] = field(default_factory=dict)
    biased: Calibration | None = None

    def __post_init__(self) -> None:
        if self.gates and (self.biased is None or not set(self.gates) <= set(self.biased.floors)):
            raise ValueError("a gated latent needs the scale of its biased case type")
        if self.block_windows < 1:
            raise ValueError(f"block_windows must be >= 1, got {self.block_windows}")
        if self.dataset is not None and (
            self.dataset.block_windows < 2 or self.dataset.dataset is not None
        ):
            raise ValueError("the `dataset` calibration needs block_windows >= 2 and no own one")
        if self.uses_residual and self.unmeasured is None:
            raise ValueError(
                "a calibration with a residual weight needs its `unmeasured` calibration (for "
                "windows without measured motor forces): recalibrate with `hpinn calibrate`"
            )
        if self.unmeasured is not None and self.unmeasured.uses_residual:
            raise ValueError("the `unmeasured` calibration cannot have a residual weight")

    @property
    def uses_residual(self) -> bool:
        """Whether ρ (the measured motor forces) enters the normaliser of any latent."""
        return any(float(v) != 0.0 for v in self.residual_weights.values())

    def for_unmeasured(self) -> Calibration:
        """The calibration for windows without measured motor forces."""
        return self if self.unmeasured is None else self.unmeasured

    def q(self, name: str, level: float | None = None) -> float:
        """q̂ of ``name`` at ``level`` (default: `level`); the level must be calibrated."""
        key = _level_key(self.level if level is None else level)
        table = self.quantiles[name]
        if key not in table:
            raise ValueError(f"level {key} is not calibrated for {name}; calibrated: {list(table)}")
        return float(table[key])

    def for_case(self, name: str, z: float | None) -> Calibration:
        """The calibration of latent ``name`` for a case with statistic ``z``
        (`case_statistic`; None: unknown, taken as biased, the wider type): `biased` where
        ``name`` is gated and z > its z₀ (or unknown), else this one."""
        if name not in self.gates or self.biased is None:
            return self
        if z is None or not math.isfinite(z) or z > float(self.gates[name]):
            return self.biased
        return self

    def scale(self, name: str) -> Scale:
        """The normaliser weights of ``name``."""
        return Scale(
            floor=float(self.floors[name]),
            sigma=float(self.sigma_weights.get(name, 1.0)),
            residual=float(self.residual_weights.get(name, 0.0)),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": METHOD,
            "level": self.level,
            "floors": dict(self.floors),
            "quantiles": {k: dict(v) for k, v in self.quantiles.items()},
            "sigma_weights": dict(self.sigma_weights),
            "residual_weights": dict(self.residual_weights),
            "unmeasured": None if self.unmeasured is None else _scales_dict(self.unmeasured),
            "dataset": None if self.dataset is None else _dataset_dict(self.dataset),
            "perturbations": [p.to_dict() for p in self.perturbations],
            "info": dict(self.info),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Calibration:
        """Read a manifest record: this method's, or the first method's
        (``"perturbation-conformal"``: σ weight 1, no residual term, the same intervals as
        before).

        Raises:
            ValueError: an unknown method, or a record without a key the method needs.
        """
        method = data.get("method")
        if method not in (METHOD, *LEGACY_METHODS):
            raise ValueError(
                f"unknown uncertainty method {method!r}; known: "
                f"{', '.join((METHOD, *LEGACY_METHODS))} "
                "(recalibrate the checkpoint with `hpinn calibrate`)"
            )
        try:
            perturbations = tuple(Perturbation.from_dict(p) for p in data["perturbations"])
            level = float(data["level"])
            own = _scales_from_dict(data)
            raw = data.get("unmeasured") if method == METHOD else None
            fallback = None if raw is None else _scales_from_dict(raw)
            raw_blocks = data.get("dataset") if method == METHOD else None
            blocks = None if raw_blocks is None else _scales_from_dict(raw_blocks)
            block_windows = None if raw_blocks is None else int(raw_blocks["block_windows"])
            block_set = (
                perturbations
                if raw_blocks is None or "perturbations" not in raw_blocks
                else tuple(Perturbation.from_dict(p) for p in raw_blocks["perturbations"])
            )
            raw_gates = {} if raw_blocks is None else raw_blocks.get("gates") or {}
            gates = {str(k): float(v) for k, v in raw_gates.items()}
            biased = None
            if gates and raw_blocks is not None:
                biased = _scales_from_dict(raw_blocks["biased"])
                if any(biased["residual_weights"].values()):
                    raise ValueError("the biased case type has no residual term")
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(
                f"the manifest's uncertainty record ({method}) is incomplete or malformed "
                f"({type(exc).__name__}: {exc}); recalibrate with `hpinn calibrate`"
            ) from exc
        unmeasured = (
            None if fallback is None else cls(level=level, perturbations=perturbations, **fallback)
        )
        dataset = None
        if blocks is not None and block_windows is not None:
            kind = None
            if biased is not None:
                kind = cls(level=level, perturbations=block_set, block_windows=block_windows,
                           **biased)  # fmt: skip
            dataset = cls(level=level, perturbations=block_set, unmeasured=unmeasured,
                          block_windows=block_windows, gates=gates, biased=kind,
                          **blocks)  # fmt: skip
        return cls(
            level=level,
            perturbations=perturbations,
            info=dict(data.get("info", {})),
            unmeasured=unmeasured,
            dataset=dataset,
            **own,
        )


class Scale(NamedTuple):
    """The normaliser u = floor + sigma·σ + residual·ρ of one latent (floor in N or kg)."""

    floor: float
    sigma: float = 1.0
    residual: float = 0.0


def _scales_dict(cal: Calibration) -> dict[str, Any]:
    return {
        "floors": dict(cal.floors),
        "quantiles": {k: dict(v) for k, v in cal.quantiles.items()},
        "sigma_weights": dict(cal.sigma_weights),
    }


def _dataset_dict(cal: Calibration) -> dict[str, Any]:
    out = {
        **_scales_dict(cal),
        "residual_weights": dict(cal.residual_weights),
        "block_windows": cal.block_windows,
        "perturbations": [p.to_dict() for p in cal.perturbations],
    }
    if cal.gates and cal.biased is not None:  # absent otherwise: records as before
        out["gates"] = {k: float(v) for k, v in cal.gates.items()}
        out["biased"] = _scales_dict(cal.biased)
    return out


def _scales_from_dict(data: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "floors": {str(k): float(v) for k, v in data["floors"].items()},
        "quantiles": {
            str(k): {str(lv): float(q) for lv, q in v.items()} for k, v in data["quantiles"].items()
        },
        "sigma_weights": {str(k): float(v) for k, v in data.get("sigma_weights", {}).items()},
        "residual_weights": {str(k): float(v) for k, v in data.get("residual_weights", {}).items()},
    }


def _level_key(level: float) -> str:
    return f"{level:g}"


def calibration_of(manifest: Any) -> Calibration | None:
    """The manifest's calibration (``Manifest`` or dict), or None for an uncalibrated one.

    Raises:
        ValueError: the record is of an unknown method or malformed (`Calibration.from_dict`).
    """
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


class _Pass(NamedTuple):
    """One perturbed forward pass: its latents ``(B, T)`` and motor forces ``(B, T, 2)``."""

    latents: dict[str, FloatArray]
    forces: FloatArray


def _perturbed_passes(
    model: nn.Module,
    batch: SequenceBatch,
    perturbations: Sequence[Perturbation],
    material: MaterialConfig | None,
) -> list[_Pass]:
    """Run the model once per perturbation: its ``shovel`` and ``material`` replaced on a
    shallow copy (the weights are shared), the perturbed material passed as the McKyes
    override."""
    base_shovel: ShovelConfig = cast(Any, model).shovel
    base_material = _base_material(model, material)
    out: list[_Pass] = []
    for p in perturbations:
        shovel, mat = p.apply(base_shovel, base_material)
        clone: Any = copy.copy(model)  # shares parameters and submodules
        clone.shovel = shovel
        clone.material = mat
        pred = _forward(clone, batch, mat)
        out.append(_Pass(_latents(pred), pred.motor_forces.detach().double().cpu().numpy()))
    return out


def _spread(nominal: Mapping[str, FloatArray], passes: Sequence[_Pass]) -> dict[str, FloatArray]:
    total = {name: np.zeros_like(value) for name, value in nominal.items()}
    for p in passes:
        for name in total:
            total[name] += (p.latents[name] - nominal[name]) ** 2
    k = max(len(passes), 1)
    return {name: np.sqrt(value / k) for name, value in total.items()}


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
    return _spread(nominal, _perturbed_passes(model, batch, perturbations, material))


def residual_sensitivity(
    residual: npt.ArrayLike,
    force_changes: Sequence[npt.ArrayLike],
    latent_changes: Mapping[str, Sequence[npt.ArrayLike]],
    mask: npt.ArrayLike,
    *,
    prior: float = RESIDUAL_PRIOR,
) -> dict[str, FloatArray]:
    """ρ(t) per latent, ``(B, T)``: the latent shift the measured motor forces point at.

    Per window b, the motor-force residual r = F_measured − F̂ (N, ``(T, 2)``: hoist,
    crowd) is regressed on the motor-force changes X_k = F̂_k − F̂ of the K perturbed
    passes (ridge, every channel divided by its RMS residual s_j over the window so that the
    noise has unit scale):

        α = (X̃ᵀX̃ + I/prior²)⁻¹ X̃ᵀ r̃,   X̃ = X / s,  r̃ = r / s      (α_k: dimensionless)
        ρ_y(t) = | Σ_k α_k (ŷ_k(t) − ŷ(t)) |                        (N or kg, like y)

    i.e. one Gauss-Newton step of identifying the configuration from the window's motor
    forces, with a Gaussian prior of scale ``prior`` on α (a perturbation is one prior
    standard deviation). Where the forces are explained as well as the noise allows, α ≈ 0
    and ρ ≈ 0; where the model explains them worse along a direction that moves the
    latent, ρ grows. Perturbations that change no latent (masses, sheave) act as nuisance
    directions that absorb a rigid-body misfit.

    Args:
        residual: ``(B, T, 2)`` measured minus nominal motor forces (N); NaN where not
            measured.
        force_changes: K arrays ``(B, T, 2)``, F̂_k − F̂ (N).
        latent_changes: latent -> K arrays ``(B, T)``, ŷ_k − ŷ (N or kg).
        mask: ``(B, T)`` real samples.
        prior: prior standard deviation of α_k (> 0).

    Returns:
        latent -> ``(B, T)``; NaN on every sample of a window with no measured force.
    """
    fit = residual_fit(residual, force_changes, latent_changes, mask, prior=prior)
    return {name: np.abs(shift) for name, shift in fit.shift.items()}


class ResidualFit(NamedTuple):
    """The latent shift the measured motor forces point at, and its posterior spread.

    Attributes:
        shift: latent -> ``(B, T)``, Σ_k α_k (ŷ_k(t) − ŷ(t)) (signed; N or kg); NaN on the
            windows without a measured force.
        sd: latent -> ``(B, T)``, sqrt(J(t)ᵀ Σ_α J(t)) with J_k(t) = ŷ_k(t) − ŷ(t) and Σ_α
            the posterior covariance of α: the part of the shift the noise alone would give.
        alpha: ``(B, K)`` the α of each window's block (dimensionless), or None.
        cov: ``(B, K, K)`` the Σ_α of each window's block, or None.
    """

    shift: dict[str, FloatArray]
    sd: dict[str, FloatArray]
    alpha: FloatArray | None = None
    cov: FloatArray | None = None


class ResidualStats(NamedTuple):
    """Per window and channel (hoist, crowd), the sufficient statistics of the residual fit
    (`residual_fit`) over the channel's measured samples: everything the fit of a block
    needs from a window, ``2 (K² + K + 2)`` numbers whatever its length (`residual_stats`;
    what a shovel's history keeps per window, `hpinn.case_history`).

    Attributes:
        xtx: ``(B, 2, K, K)`` Σ_t X_k(t) X_l(t), X_k = F̂_k − F̂ (N²).
        xtr: ``(B, 2, K)`` Σ_t X_k(t) r(t), r = F_measured − F̂ (N²).
        rtr: ``(B, 2)`` Σ_t r(t)² (N²).
        samples: ``(B, 2)`` measured samples (at least 1).
        measured: ``(B,)`` whether the window has any measured sample.
    """

    xtx: FloatArray
    xtr: FloatArray
    rtr: FloatArray
    samples: FloatArray
    measured: npt.NDArray[np.bool_]

    def select(self, rows: npt.ArrayLike) -> ResidualStats:
        """The statistics of some windows (an index or a boolean mask over B)."""
        idx = np.asarray(rows)
        return ResidualStats(self.xtx[idx], self.xtr[idx], self.rtr[idx], self.samples[idx],
                             self.measured[idx])  # fmt: skip


def residual_stats(
    residual: npt.ArrayLike, force_changes: Sequence[npt.ArrayLike], mask: npt.ArrayLike
) -> ResidualStats:
    """`ResidualStats` of each window: ``residual`` ``(B, T, 2)`` measured minus nominal
    motor forces (NaN where not measured), ``force_changes`` K arrays ``(B, T, 2)``,
    ``mask`` ``(B, T)`` real samples.

    Raises:
        ValueError: a shape mismatch.
    """
    r = np.asarray(residual, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    b, t = m.shape
    k = len(force_changes)
    if r.shape != (b, t, 2):
        raise ValueError(f"residual must have shape {(b, t, 2)}, got {r.shape}")
    valid = m[..., None] & np.isfinite(r)  # (B, T, 2)
    measured: npt.NDArray[np.bool_] = np.asarray(valid.any(axis=(1, 2)), dtype=bool)
    rz = np.where(valid, r, 0.0)
    count = np.maximum(valid.sum(axis=1), 1).astype(np.float64)  # (B, 2)
    x = np.zeros((b, t, 2, k))
    for j, f in enumerate(force_changes):
        x[..., j] = np.where(valid, np.asarray(f, dtype=np.float64), 0.0)
    return ResidualStats(
        xtx=np.einsum("btck,btcl->bckl", x, x),
        xtr=np.einsum("btck,btc->bck", x, rz),
        rtr=np.einsum("btc,btc->bc", rz, rz),
        samples=count,
        measured=measured,
    )


def fit_blocks(
    stats: ResidualStats,
    blocks: npt.ArrayLike | None = None,
    *,
    prior: float = RESIDUAL_PRIOR,
) -> tuple[FloatArray, FloatArray]:
    """α and Σ_α of each window's block (``(B, K)``, ``(B, K, K)``) from the windows'
    `ResidualStats`: the ridge fit of `residual_fit`, the normal equations summed over the
    windows of a block (``blocks``: one label per window; None: each window alone), each
    window and channel divided by its noise scale s_j = the RMS residual the previous fit
    leaves (`_NOISE_ITERATIONS` fits; the first s_j is the raw residual's)::

        s_j² = (rᵀr − 2 αᵀXᵀr + αᵀXᵀXα) / n_j
        α = (Σ_b Σ_j XᵀX / s_j² + I/prior²)⁻¹ Σ_b Σ_j Xᵀr / s_j²,   Σ_α = (…)⁻¹

    Raises:
        ValueError: ``prior`` ≤ 0, or ``blocks`` has not one label per window.
    """
    if not prior > 0:
        raise ValueError(f"prior must be > 0, got {prior}")
    b, k = stats.xtr.shape[0], stats.xtr.shape[2]
    labels = np.arange(b) if blocks is None else np.asarray(blocks).reshape(-1)
    if labels.shape[0] != b:
        raise ValueError(f"blocks has {labels.shape[0]} labels for {b} windows")
    _, block = np.unique(labels, return_inverse=True)  # (B,) block index per window
    block = block.reshape(-1)
    n_blocks = int(block.max()) + 1 if b else 0
    alpha: FloatArray = np.zeros((b, k))
    cov: FloatArray = np.broadcast_to(np.eye(k) * prior**2, (b, k, k)).copy()
    for _ in range(_NOISE_ITERATIONS):  # noise scale from the residual left by the fit
        left = (
            stats.rtr
            - 2.0 * np.einsum("bck,bk->bc", stats.xtr, alpha)
            + np.einsum("bckl,bk,bl->bc", stats.xtx, alpha, alpha)
        )
        s2 = np.maximum(left, 0.0) / stats.samples  # (B, 2)
        s2 = np.where(s2 > 0, s2, 1.0)
        if k == 0:
            break
        gram_w = np.einsum("bckl,bc->bkl", stats.xtx, 1.0 / s2)
        rhs_w = np.einsum("bck,bc->bk", stats.xtr, 1.0 / s2)
        gram = np.zeros((n_blocks, k, k))
        rhs = np.zeros((n_blocks, k))
        np.add.at(gram, block, gram_w)
        np.add.at(rhs, block, rhs_w)
        gram += np.eye(k) / prior**2
        alpha_blocks = np.linalg.solve(gram, rhs[..., None])[..., 0]
        alpha = np.asarray(alpha_blocks[block], dtype=np.float64)
        cov = np.asarray(np.linalg.inv(gram)[block], dtype=np.float64)
    return alpha, cov


def latent_grams(
    latent_changes: Mapping[str, Sequence[npt.ArrayLike]],
    mask: npt.ArrayLike,
    measured: npt.ArrayLike | None = None,
) -> dict[str, FloatArray]:
    """Per latent, ``(B, K, K)`` G = Σ_t J(t) J(t)ᵀ over each window's real samples, with
    J_k(t) = ŷ_k(t) − ŷ(t) (zero for a window not ``measured``): with a block's α and Σ_α,
    Σ_t shift(t)² = αᵀ G α and Σ_t sd(t)² = tr(Σ_α G) (`block_z2`)."""
    m = np.asarray(mask, dtype=bool)
    keep = np.ones(m.shape[0], dtype=bool) if measured is None else np.asarray(measured, bool)
    out: dict[str, FloatArray] = {}
    for name, changes in latent_changes.items():
        jac = np.zeros((*m.shape, len(changes)))
        for j, change in enumerate(changes):
            jac[..., j] = np.where(m, np.asarray(change, dtype=np.float64), 0.0)
        gram = np.einsum("btk,btl->bkl", jac, jac)
        out[name] = np.where(keep[:, None, None], gram, 0.0)
    return out


def block_z2(alpha: FloatArray, cov: FloatArray, gram: FloatArray) -> FloatArray:
    """Z_b² = Σ_t shift(t)² / Σ_t sd(t)² = αᵀGα / tr(Σ_α G) per block (`case_statistic`),
    from the block's α ``(N, K)``, Σ_α ``(N, K, K)`` and summed `latent_grams` ``(N, K, K)``;
    0 where the denominator is 0 (no measured sample)."""
    num = np.einsum("nk,nkl,nl->n", alpha, gram, alpha)
    den = np.einsum("nkl,nlk->n", cov, gram)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0))


def residual_fit(
    residual: npt.ArrayLike,
    force_changes: Sequence[npt.ArrayLike],
    latent_changes: Mapping[str, Sequence[npt.ArrayLike]],
    mask: npt.ArrayLike,
    *,
    prior: float = RESIDUAL_PRIOR,
    blocks: npt.ArrayLike | None = None,
) -> ResidualFit:
    """The ridge fit of `residual_sensitivity`, over single windows or blocks of windows.

    With ``blocks`` (one label per window), the windows with the same label share one α:
    the normal equations are summed over them (each window keeps its own noise scale s_j),

        α = (Σ_b X̃_bᵀX̃_b + I/prior²)⁻¹ Σ_b X̃_bᵀ r̃_b,   Σ_α = (Σ_b X̃_bᵀX̃_b + I/prior²)⁻¹

    so that a bias common to the windows of one shovel (a wrong material) adds up while the
    measurement noise averages out: Σ_α shrinks about as 1/N over N windows. Σ_α is the
    posterior covariance of α under the Gaussian model with unit noise after the scaling;
    ``sd`` maps it to the latent. None: one block per window (`residual_sensitivity`).
    Computed from each window's `ResidualStats` (`residual_stats`, `fit_blocks`): the fit
    of a shovel's streamed windows (`hpinn.case_history`) is the same arithmetic.

    Raises:
        ValueError: ``prior`` ≤ 0, a shape mismatch, or ``blocks`` has not one label per
            window.
    """
    if not prior > 0:
        raise ValueError(f"prior must be > 0, got {prior}")
    stats = residual_stats(residual, force_changes, mask)
    alpha, cov = fit_blocks(stats, blocks, prior=prior)
    b, t = np.asarray(mask).shape
    k = len(force_changes)
    shift_out: dict[str, FloatArray] = {}
    sd_out: dict[str, FloatArray] = {}
    for name, changes in latent_changes.items():
        jac = np.zeros((b, t, k))
        for j, change in enumerate(changes):
            jac[..., j] = np.asarray(change, dtype=np.float64)
        shift = np.einsum("btk,bk->bt", jac, alpha)
        var = np.einsum("btk,bkl,btl->bt", jac, cov, jac)
        shift_out[name] = np.where(stats.measured[:, None], shift, np.nan)
        sd_out[name] = np.where(stats.measured[:, None], np.sqrt(np.maximum(var, 0.0)), np.nan)
    return ResidualFit(shift_out, sd_out, alpha, cov)


class Sensitivities(NamedTuple):
    """The nominal latents and their two sensitivities, latent -> ``(B, T)`` each.

    Attributes:
        nominal: ŷ (N or kg).
        sigma: σ, the spread under the perturbations (`sensitivity`).
        rho: ρ, the shift the measured motor forces point at (`residual_sensitivity`;
            NaN on windows without measured forces), or None when not computed.
        rho_block: ρ from the residual fitted over blocks of windows (`residual_fit` with
            `window_blocks`; NaN on windows without measured forces or outside a block), or
            None when not computed.
        block_sd: the block fit's posterior sd of the same shift (`ResidualFit.sd`: what
            the noise alone would give), with ``rho_block``.
        case_z: latent -> ``(B,)``, the case statistic Z of each window's case
            (`case_statistic`; NaN outside a block), with ``rho_block`` where the cases are
            known (`dataset_sensitivities`).
    """

    nominal: dict[str, FloatArray]
    sigma: dict[str, FloatArray]
    rho: dict[str, FloatArray] | None
    rho_block: dict[str, FloatArray] | None = None
    block_sd: dict[str, FloatArray] | None = None
    case_z: dict[str, FloatArray] | None = None


def window_blocks(
    n_windows: int, block_windows: int, cases: Sequence[Any] | None = None
) -> npt.NDArray[np.int64]:
    """Block label per window for the block fit of the residual (`residual_fit`).

    Within each case (a run of equal labels in ``cases``: one shovel, e.g. one file; None:
    all windows are one case), consecutive windows form blocks of ``block_windows``; the
    remainder joins the case's last block (a block has ``block_windows`` to
    2·``block_windows`` − 1 windows). A case with fewer than ``block_windows`` windows gets
    no block: label −1 (its windows use the per-window calibration).

    Raises:
        ValueError: ``block_windows`` < 1, or ``cases`` has not one label per window.
    """
    if block_windows < 1:
        raise ValueError(f"block_windows must be >= 1, got {block_windows}")
    out = np.full(n_windows, -1, dtype=np.int64)
    next_label = 0
    for start, end in _case_runs(n_windows, cases):
        n_full = (end - start) // block_windows
        if n_full > 0:
            idx = np.minimum(np.arange(end - start) // block_windows, n_full - 1)
            out[start:end] = next_label + idx
            next_label += n_full
    return out


def _case_runs(n_windows: int, cases: Sequence[Any] | None) -> list[tuple[int, int]]:
    """(start, end) of each run of equal labels in ``cases`` (None: one run)."""
    labels = list(cases) if cases is not None else [0] * n_windows
    if len(labels) != n_windows:
        raise ValueError(f"cases has {len(labels)} labels for {n_windows} windows")
    runs: list[tuple[int, int]] = []
    start = 0
    while start < n_windows:
        end = start
        while end < n_windows and labels[end] == labels[start]:
            end += 1
        runs.append((start, end))
        start = end
    return runs


def case_statistic(
    block_z2: npt.ArrayLike, blocks: npt.ArrayLike, cases: Sequence[Any] | None = None
) -> FloatArray:
    """The case statistic Z per window: over the blocks of the window's case (a run of
    equal labels in ``cases``; None: one case),

        Z² = mean_blocks Z_b²,   Z_b² = Σ_t shift(t)² / Σ_t sd(t)²   (the block's samples)

    with shift and sd the block fit's latent shift and its noise-only posterior sd
    (`residual_fit`): Z_b ≈ 1 where the block's motor forces are explained as well as the
    noise allows along the directions that move the latent, and grows with a bias common to
    the block's windows (a wrong material). The mean over blocks (not one fit over the
    case) keeps Z's expected value independent of the file's length: a long file gives a
    steadier Z, not a larger one.

    Args:
        block_z2: ``(B,)`` Z_b² of each window's block (NaN outside a block).
        blocks: ``(B,)`` `window_blocks` labels (−1: outside a block).
        cases: label per window, as given to `window_blocks`.

    Returns:
        ``(B,)`` Z of the window's case; NaN for a case without a block.
    """
    z2 = np.asarray(block_z2, dtype=np.float64).reshape(-1)
    lab = np.asarray(blocks).reshape(-1)
    out = np.full(z2.shape[0], np.nan)
    for start, end in _case_runs(z2.shape[0], cases):
        own = lab[start:end]
        inside = own >= 0
        if not inside.any():
            continue
        _, first = np.unique(own[inside], return_index=True)
        values = z2[start:end][inside][first]
        out[start:end] = math.sqrt(float(np.mean(values)))
    return out


def _sensitivities(
    model: nn.Module,
    batch: SequenceBatch,
    perturbations: Sequence[Perturbation],
    material: MaterialConfig | None,
    measured: FloatArray | None,
    nominal: Mapping[str, FloatArray] | None = None,
    nominal_forces: FloatArray | None = None,
    blocks: npt.NDArray[np.int64] | None = None,
    window_rho: bool = True,
) -> Sensitivities:
    """Nominal latents (computed unless given), σ and, with ``measured`` ``(B, T, 2)``
    motor forces, ρ (unless not ``window_rho``), for one chunk; with ``blocks``
    (`window_blocks` labels of the chunk's windows, whole blocks only) also the block ρ, its
    sd and, in ``case_z``, each window's block Z_b² (`dataset_sensitivities` turns it into
    the case statistic, `case_statistic`)."""
    if nominal is None or nominal_forces is None:
        pred = _forward(model, batch, material)
        nominal = _latents(pred)
        nominal_forces = pred.motor_forces.detach().double().cpu().numpy()
    passes = _perturbed_passes(model, batch, perturbations, material)
    sigma = _spread(nominal, passes)
    rho = rho_block = block_sd = z2_blocks = None
    if measured is not None:
        args = (
            measured - nominal_forces,
            [p.forces - nominal_forces for p in passes],
            {name: [p.latents[name] - y for p in passes] for name, y in nominal.items()},
            batch.mask.cpu().numpy(),
        )
        rho = residual_sensitivity(*args) if window_rho or blocks is None else None
        if blocks is not None:
            alone = blocks < 0  # outside a block: a label of its own, then NaN
            labels = np.where(alone, -1 - np.arange(blocks.shape[0]), blocks)
            fit = residual_fit(*args, blocks=labels)
            rho_block = {
                k: np.where(alone[:, None], np.nan, np.abs(v)) for k, v in fit.shift.items()
            }
            block_sd = {k: np.where(alone[:, None], np.nan, v) for k, v in fit.sd.items()}
            z2_blocks = _block_z2(fit, labels, args[2], batch.mask.cpu().numpy(), alone)
    return Sensitivities(dict(nominal), sigma, rho, rho_block, block_sd, z2_blocks)


def _block_z2(
    fit: ResidualFit,
    labels: npt.NDArray[np.int64],
    latent_changes: Mapping[str, Sequence[npt.ArrayLike]],
    mask: npt.NDArray[np.bool_],
    alone: npt.NDArray[np.bool_],
) -> dict[str, FloatArray]:
    """Z_b² (`case_statistic`, `block_z2`) of each window's block, latent -> ``(B,)`` (NaN
    alone)."""
    assert fit.alpha is not None and fit.cov is not None
    _, index = np.unique(labels, return_inverse=True)
    index = index.reshape(-1)
    n = int(index.max()) + 1 if index.size else 0
    first = np.zeros(n, dtype=np.int64)
    first[index[::-1]] = np.arange(index.size)[::-1]  # a window of each block
    k = fit.alpha.shape[1]
    out: dict[str, FloatArray] = {}
    for name, gram in latent_grams(latent_changes, mask).items():
        measured = np.asarray(np.isfinite(fit.shift[name]).all(axis=1), dtype=bool)
        summed = np.zeros((n, k, k))
        np.add.at(summed, index, np.where(measured[:, None, None], gram, 0.0))
        z2 = block_z2(fit.alpha[first], fit.cov[first], summed)[index]
        out[name] = np.where(alone, np.nan, z2)
    return out


def _scoring_mask(name: str, batch: SequenceBatch) -> npt.NDArray[np.bool_]:
    mask = batch.mask.cpu().numpy()
    if name in _IN_PILE:
        mask = mask & (batch.depth.double().cpu().numpy() > 0)
    return mask


def _normaliser(s: Scale, sigma: FloatArray, rho: FloatArray | None) -> FloatArray:
    u = s.floor + s.sigma * sigma
    if s.residual != 0.0 and rho is not None:
        u = u + s.residual * rho
    return u


def batch_intervals(
    nominal: Mapping[str, FloatArray],
    sigma: Mapping[str, FloatArray],
    batch: SequenceBatch,
    calibration: Calibration,
    level: float | None = None,
    rho: Mapping[str, FloatArray] | None = None,
    rho_block: Mapping[str, FloatArray] | None = None,
    sigma_block: Mapping[str, FloatArray] | None = None,
    case_z: Mapping[str, FloatArray] | None = None,
) -> dict[str, Interval]:
    """The ``level`` intervals ``(B, T)`` of every latent in ``nominal`` (module docstring).

    ``rho``: the residual sensitivity (`residual_sensitivity`); the windows where it is
    finite use the calibration with the measured motor forces, the others (and all, when
    None or when the calibration has no residual term) `Calibration.for_unmeasured`.
    ``rho_block``: the block residual (`Sensitivities.rho_block`, fitted with the
    ``block_windows`` of `Calibration.dataset`); the windows where it is finite use
    `Calibration.dataset` (when the calibration has one), with σ ``sigma_block`` (from the
    dataset calibration's perturbations; None: ``sigma``). ``case_z``: latent -> ``(B,)``
    the case statistic of each window (`Sensitivities.case_z`); where the dataset
    calibration gates a latent, a window whose Z exceeds the gate (or without Z) takes the
    biased case type's scale (`Calibration.for_case`).
    """
    depth = batch.depth.double().cpu().numpy()
    fallback = calibration.for_unmeasured()
    out: dict[str, Interval] = {}
    for name, y in nominal.items():
        half = fallback.q(name, level) * _normaliser(fallback.scale(name), sigma[name], None)
        r = None if rho is None or not calibration.uses_residual else rho.get(name)
        if r is not None:
            rows: npt.NDArray[np.bool_] = np.asarray(np.isfinite(r).all(axis=1), dtype=bool)
            with np.errstate(invalid="ignore"):
                own = calibration.q(name, level) * _normaliser(
                    calibration.scale(name), sigma[name], np.nan_to_num(r)
                )
            half = np.where(rows[:, None], own, half)
        rb = None if rho_block is None or calibration.dataset is None else rho_block.get(name)
        if rb is not None and calibration.dataset is not None:
            rows = np.asarray(np.isfinite(rb).all(axis=1), dtype=bool)
            blocked = calibration.dataset
            sb = sigma[name] if sigma_block is None else sigma_block[name]
            own = blocked.q(name, level) * _normaliser(blocked.scale(name), sb, np.nan_to_num(rb))
            if name in blocked.gates and blocked.biased is not None:
                z = None if case_z is None else case_z.get(name)
                zs = np.full(rows.shape[0], np.nan) if z is None else np.asarray(z)
                rr = np.nan_to_num(rb)
                for i, v in enumerate(zs):  # per row: its case's type
                    own[i] = typed_half(blocked, name, float(v), sb[i], level, rr[i])
            half = np.where(rows[:, None], own, half)
        out[name] = latent_interval(
            name, y, half, depth, calibration.level if level is None else level
        )
    return out


def typed_half(
    dataset: Calibration,
    name: str,
    z: float | None,
    sigma: FloatArray,
    level: float | None = None,
    rho: FloatArray | None = None,
) -> FloatArray:
    """The half-width q̂ u of latent ``name`` for a case with statistic ``z`` under a
    dataset calibration with case types (`Calibration.for_case`: the biased type's floor, a
    and q̂ above the gate or for an unknown z, else the quiet type's), with σ ``sigma`` from
    the dataset calibration's perturbations; ``rho``: the block ρ, used only by a quiet type
    with a residual weight (`calibrate` fits none)."""
    kind = dataset.for_case(name, z)
    return kind.q(name, level) * _normaliser(
        kind.scale(name), sigma, rho if kind is dataset else None
    )


def latent_interval(
    name: str, nominal: FloatArray, half: FloatArray, depth: FloatArray, level: float
) -> Interval:
    """ŷ ± half, with F_t and F_n zero out of the pile (depth ≤ 0: their interval [0, 0])
    and the F_t and m_t bounds clipped at 0 (both are ≥ 0)."""
    if name in _IN_PILE:
        half = np.where(depth > 0, half, 0.0)
    lower, upper = nominal - half, nominal + half
    if name in _NONNEGATIVE:
        lower = np.maximum(lower, 0.0)
    return Interval(lower, upper, level)


def conformal_quantile(scores: npt.ArrayLike, level: float) -> float:
    """The split-conformal quantile: the ⌈(n + 1)·level⌉-th smallest score (inf if n is too
    small for the level)."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    n = s.size
    rank = math.ceil((n + 1) * level)
    if rank > n or n == 0:
        return float("inf")
    return float(np.partition(s, rank - 1)[rank - 1])


def _fit_scale(
    err: FloatArray,
    sigma: FloatArray,
    rho: FloatArray | None,
    labels: npt.NDArray[Any],
    level: float,
    mean_abs: float,
) -> Scale:
    """The (floor, a, b) of the grids with the narrowest mean interval at ``level``."""
    best: tuple[float, Scale] | None = None  # (mean width, scale)
    for c in FLOOR_GRID:
        for a in SIGMA_GRID:
            for b in RESIDUAL_GRID if rho is not None else (0.0,):
                s = Scale(c * mean_abs, a, b)
                u = _normaliser(s, sigma, rho)
                q = _grouped_quantile(err / u, labels, level)
                width = 2.0 * q * float(np.mean(u))
                if best is None or width < best[0]:
                    best = (width, s)
    assert best is not None
    return best[1]


def calibrate(
    model: nn.Module,
    batch: SequenceBatch,
    *,
    level: float = 0.9,
    perturbations: Sequence[Perturbation] = DEFAULT_PERTURBATIONS,
    groups: Sequence[str] | None = None,
    info: Mapping[str, Any] | None = None,
    chunk_size: int = 256,
    residual: bool = True,
    sensitivities: Sensitivities | None = None,
    block_windows: int | None = DEFAULT_BLOCK_WINDOWS,
    cases: Sequence[str] | None = None,
    dataset_perturbations: Sequence[Perturbation] | None = None,
    block_sensitivities: Sensitivities | None = None,
    case_types: bool = True,
) -> Calibration:
    """Fit the normalisers and q̂ on a batch with the true latents (synthetic data).

    Two calibrations are fitted on the same samples: one for windows with measured motor
    forces (floor, a, b from `FLOOR_GRID` × `SIGMA_GRID` × `RESIDUAL_GRID`, the narrowest
    mean width at ``level``) and one for windows without (b = 0), the `Calibration`'s
    ``unmeasured``. A grid point whose normaliser does not follow the error loses on width,
    so b = 0 is kept when ρ does not help (the calibration then stores no residual term).
    The normaliser and q̂ come from the same cycles: choosing on half of them and computing
    q̂ on the other half was measured (docs/results.md) and only widened the per-case
    intervals, since the max over groups of half-size quantiles is more conservative.

    Args:
        groups: optional label per cycle (e.g. the file a cycle came from: one simulated
            case each). Given, q̂ is the largest of the groups' own conformal quantiles, so
            that each group is covered at the level (group-conditional, "Mondrian"
            calibration; wider in the easy groups); None pools every sample (marginal).
        residual: fit the residual term (needs the batch's motor forces); False: σ only.
        sensitivities: ``dataset_sensitivities(model, batch, perturbations)`` if already
            computed (not recomputed; its ρ is used only with ``residual``, its block ρ
            only when computed with ``block_windows`` and ``cases`` as given here).
        block_windows: also fit `Calibration.dataset`, for datasets whose residual is
            fitted in blocks of this many consecutive windows of one case (`residual_fit`);
            None (or ``residual=False``): no dataset calibration. It is kept only where the
            block ρ narrows some latent's interval (a residual weight ≠ 0), and only when
            every case has at least ``block_windows`` cycles (a case without a block would
            be missing from its calibration).
        cases: label per cycle of the shovel it comes from (one simulated case each);
            blocks never mix cases. None: ``groups``, or else the batch is one case.
        dataset_perturbations: the perturbations of the dataset calibration (None:
            `DATASET_PERTURBATIONS`, ``each+rigid``: the directions that represent a wrong
            material and absorb a rigid-body misfit; the per-window calibration keeps
            ``perturbations``, so that a single window's cost is unchanged).
        block_sensitivities: ``dataset_sensitivities(model, batch, dataset_perturbations,
            block_windows=block_windows, cases=cases)`` if already computed.
        case_types: in the dataset calibration, split the cases by their statistic Z
            (`case_statistic`) into a quiet and a biased type where their Z show a gap of
            `CASE_SPLIT_RATIO` (`Calibration.gates`), each type with its own floor, a and
            q̂ and no residual term; False (or no gap, or a case with fewer than
            `CASE_MIN_BLOCKS` blocks): one type, u = f + a σ + b ρ_block (the second
            round's method).

    Raises:
        ValueError: the batch has no true latents, or the model estimates none, or
            ``groups`` has not one label per cycle.
    """
    if groups is not None and len(groups) != batch.batch_size:
        raise ValueError(f"groups has {len(groups)} labels for {batch.batch_size} cycles")
    use_forces = residual and batch.motor_forces is not None
    blocked = (
        block_windows if use_forces and block_windows is not None and block_windows > 1 else None
    )
    block_set = tuple(
        DATASET_PERTURBATIONS if dataset_perturbations is None else dataset_perturbations
    )
    case_labels = cases if cases is not None else groups
    if sensitivities is None:
        sensitivities = dataset_sensitivities(
            model, batch, perturbations, None, chunk_size, use_forces,
            blocked if block_set == tuple(perturbations) else None, case_labels,
        )  # fmt: skip
    nominal, sigma, rho = sensitivities.nominal, sensitivities.sigma, sensitivities.rho
    if not use_forces:
        rho = None
    rho_block = sigma_block = case_z = None
    if blocked is not None:
        if block_sensitivities is None:
            if block_set == tuple(perturbations) and sensitivities.rho_block is not None:
                block_sensitivities = sensitivities
            else:
                block_sensitivities = dataset_sensitivities(
                    model, batch, block_set, None, chunk_size, True, blocked, case_labels
                )
        rho_block, sigma_block = block_sensitivities.rho_block, block_sensitivities.sigma
        case_z = block_sensitivities.case_z if case_types else None
        labels_b = window_blocks(batch.batch_size, blocked, case_labels)
        runs = _case_runs(batch.batch_size, case_labels)
        fewest = min(len(np.unique(labels_b[a:b][labels_b[a:b] >= 0])) for a, b in runs)
        if fewest < CASE_MIN_BLOCKS:
            case_z = None  # a case's Z from fewer blocks is too noisy to place the gate
    if not nominal:
        raise ValueError("the model estimates no latents (F_t, F_n, m_t): nothing to calibrate")
    labels = np.asarray(groups if groups is not None else [""] * batch.batch_size, dtype=object)
    label_grid = np.broadcast_to(labels[:, None], batch.mask.shape)
    levels = sorted({*LEVELS, level})
    fits: dict[str, dict[str, Any]] = {
        "measured": {},
        "unmeasured": {},
        "dataset": {},
        "biased": {},
    }
    gates: dict[str, float] = {}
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
        sig, lab = sigma[name][m], label_grid[m]
        r = None if rho is None else np.nan_to_num(rho[name][m])
        mean_abs = float(np.mean(np.abs(y_hat[m]))) or 1.0
        for mode, rr in (("unmeasured", None), ("measured", r)):
            s = _fit_scale(err, sig, rr, lab, level, mean_abs)
            scores = err / _normaliser(s, sig, rr)
            fits[mode][name] = (
                s,
                {_level_key(lv): _grouped_quantile(scores, lab, lv) for lv in levels},
            )
        if rho_block is not None and sigma_block is not None:
            rb = rho_block[name][m]
            inside = np.isfinite(rb)
            if inside.all():  # every case has a block: a case left out would not be covered
                sg = sigma_block[name][m][inside]
                e, lb, rr = err[inside], lab[inside], rb[inside]
                zc = None
                if case_z is not None:
                    zc = np.broadcast_to(case_z[name][:, None], batch.mask.shape)[m][inside]
                gate = None if zc is None else case_split(zc)
                if gate is None:
                    s = _fit_scale(e, sg, rr, lb, level, mean_abs)
                    scores = e / _normaliser(s, sg, rr)
                    fits["dataset"][name] = (
                        s,
                        {_level_key(lv): _grouped_quantile(scores, lb, lv) for lv in levels},
                    )
                else:
                    assert zc is not None
                    gates[name] = gate
                    for kind, part in (("dataset", zc <= gate), ("biased", zc > gate)):
                        s = _fit_scale(e[part], sg[part], None, lb[part], level, mean_abs)
                        scores = e[part] / _normaliser(s, sg[part], None)
                        fits[kind][name] = (
                            s,
                            {
                                _level_key(lv): _grouped_quantile(scores, lb[part], lv)
                                for lv in levels
                            },
                        )
        samples[name] = int(m.sum())

    def build(
        mode: str,
        unmeasured: Calibration | None,
        extra: Mapping[str, Any],
        dataset: Calibration | None = None,
        windows: int = 1,
    ) -> Calibration:
        table = fits[mode]
        weights = {k: v[0].residual for k, v in table.items()}
        kind = None
        if mode == "dataset" and gates:
            kind = Calibration(
                level=level,
                floors={k: v[0].floor for k, v in fits["biased"].items()},
                quantiles={k: v[1] for k, v in fits["biased"].items()},
                perturbations=block_set,
                sigma_weights={k: v[0].sigma for k, v in fits["biased"].items()},
                block_windows=windows,
            )
        return Calibration(
            level=level,
            floors={k: v[0].floor for k, v in table.items()},
            quantiles={k: v[1] for k, v in table.items()},
            perturbations=block_set if mode == "dataset" else tuple(perturbations),
            info=extra,
            sigma_weights={k: v[0].sigma for k, v in table.items()},
            residual_weights=weights if any(weights.values()) else {},
            unmeasured=(
                unmeasured
                if any(weights.values()) or dataset is not None or mode == "dataset"
                else None
            ),
            block_windows=windows,
            dataset=dataset,
            gates=dict(gates) if kind is not None else {},
            biased=kind,
        )

    fallback = build("unmeasured", None, {})
    if rho is None:
        fits["measured"] = fits["unmeasured"]
    dataset = None
    if (
        blocked is not None
        and set(fits["dataset"]) == set(nominal)
        and (gates or any(v[0].residual != 0.0 for v in fits["dataset"].values()))
    ):
        dataset = build("dataset", fallback, {}, windows=blocked)
    return build(
        "measured",
        fallback,
        {
            **(info or {}),
            "cycles": int(batch.batch_size),
            "samples": samples,
            "groups": sorted({str(g) for g in labels}) if groups else None,
            "residual": rho is not None,
            "block_windows": None if dataset is None else blocked,
            "dataset_perturbations": None if dataset is None else [p.name for p in block_set],
            "case_gates": None if dataset is None else dict(gates) or None,
        },
        dataset,
    )


def case_split(
    z: npt.ArrayLike, ratio: float = CASE_SPLIT_RATIO, minimum: float = CASE_Z_MIN
) -> float | None:
    """The gate z₀ between a quiet and a biased case type, from the calibration cases'
    statistics ``z`` (`case_statistic`; one value per case, repeated per sample is fine):
    of the gaps between two consecutive distinct values whose upper value is at least
    ``minimum``, the largest ratio, if it is at least ``ratio``, gives z₀ = their geometric
    mean (mid-way on a log scale: the largest margin to both types); None where no gap
    qualifies (one type)."""
    arr = np.asarray(z, dtype=np.float64).reshape(-1)
    values = np.unique(arr[np.isfinite(arr) & (arr > 0)])
    if values.size < 2:
        return None
    gaps = np.where(values[1:] >= minimum, values[1:] / values[:-1], 0.0)
    i = int(np.argmax(gaps))
    if gaps[i] < ratio:
        return None
    return float(math.sqrt(values[i] * values[i + 1]))


def _grouped_quantile(scores: FloatArray, labels: npt.NDArray[Any], level: float) -> float:
    """`conformal_quantile` of the scores, the largest over the label groups."""
    return max(conformal_quantile(scores[labels == g], level) for g in np.unique(labels))


def dataset_sensitivities(
    model: nn.Module,
    batch: SequenceBatch,
    perturbations: Sequence[Perturbation] = DEFAULT_PERTURBATIONS,
    material: MaterialConfig | None = None,
    chunk_size: int = 256,
    use_forces: bool = True,
    block_windows: int | None = None,
    cases: Sequence[Any] | None = None,
    window_rho: bool = True,
) -> Sensitivities:
    """ŷ, σ and (with ``use_forces`` and the batch's motor forces) ρ for a whole batch, in
    chunks of about ``chunk_size`` cycles; `batch_intervals` turns them into intervals for
    any calibration with the same perturbations and any level.

    With ``block_windows``, also the block ρ (`Sensitivities.rho_block`): the residual
    fitted over blocks of that many consecutive windows of each case (``cases``: one label
    per window, e.g. its file; None: the batch is one case), `window_blocks`. A chunk never
    splits a block. ``window_rho=False`` skips the per-window ρ where the block one is
    computed (`dataset_intervals`)."""
    blocks = None
    if block_windows is not None and use_forces and batch.motor_forces is not None:
        blocks = window_blocks(batch.batch_size, block_windows, cases)
    nominal: dict[str, list[FloatArray]] = {}
    sigma: dict[str, list[FloatArray]] = {}
    rho: dict[str, list[FloatArray]] = {}
    rho_block: dict[str, list[FloatArray]] = {}
    block_sd: dict[str, list[FloatArray]] = {}
    block_z2: dict[str, list[FloatArray]] = {}
    for chunk in _chunks(batch.batch_size, chunk_size, blocks):
        sub = batch.select(chunk)
        forces = sub.motor_forces if use_forces else None
        measured = None if forces is None else forces.double().cpu().numpy()
        own = None if blocks is None else blocks[chunk]
        part = _sensitivities(
            model, sub, perturbations, material, measured, blocks=own, window_rho=window_rho
        )
        for name in part.nominal:
            nominal.setdefault(name, []).append(part.nominal[name])
            sigma.setdefault(name, []).append(part.sigma[name])
            if part.rho is not None:
                rho.setdefault(name, []).append(part.rho[name])
            if part.rho_block is not None and part.block_sd is not None:
                rho_block.setdefault(name, []).append(part.rho_block[name])
                block_sd.setdefault(name, []).append(part.block_sd[name])
            if part.case_z is not None:
                block_z2.setdefault(name, []).append(part.case_z[name])
    case_z = None
    if blocks is not None and block_z2:
        case_z = {k: case_statistic(np.concatenate(v), blocks, cases) for k, v in block_z2.items()}
    return Sensitivities(
        {k: np.concatenate(v) for k, v in nominal.items()},
        {k: np.concatenate(v) for k, v in sigma.items()},
        {k: np.concatenate(v) for k, v in rho.items()} if rho else None,
        {k: np.concatenate(v) for k, v in rho_block.items()} if rho_block else None,
        {k: np.concatenate(v) for k, v in block_sd.items()} if block_sd else None,
        case_z,
    )


def _chunks(n: int, size: int, blocks: npt.NDArray[np.int64] | None) -> list[slice]:
    """Slices of about ``size`` windows; with ``blocks``, cut only between two blocks."""
    if blocks is None:
        return [slice(start, start + size) for start in range(0, n, size)]
    out: list[slice] = []
    start = 0
    while start < n:
        end = min(start + size, n)
        while end < n and blocks[end] >= 0 and blocks[end] == blocks[end - 1]:
            end += 1
        out.append(slice(start, end))
        start = end
    return out


class CaseType(NamedTuple):
    """The case type a file's latent was given (`dataset_report`).

    Attributes:
        kind: ``"quiet"`` (the narrow type: the motor forces are explained as well as the
            noise allows along the directions that move the latent) or ``"biased"`` (they
            point at a latent shift common to the file's blocks: a configuration, e.g. a
            material, unlike the model's).
        z: the file's case statistic Z (`case_statistic`).
        gate: the calibration's z₀ for the latent.
    """

    kind: str
    z: float
    gate: float


class DatasetIntervals(NamedTuple):
    """`dataset_report`'s result: the intervals and, per gated latent, the type of each
    case (file) in the batch (one entry per case, in order; empty where the calibration
    has no case types or the file no block)."""

    intervals: dict[str, Interval]
    case_types: dict[str, list[CaseType]]


def dataset_intervals(
    model: nn.Module,
    batch: SequenceBatch,
    calibration: Calibration,
    *,
    material: MaterialConfig | None = None,
    level: float | None = None,
    chunk_size: int = 256,
    use_forces: bool = True,
    cases: Sequence[Any] | None = None,
) -> dict[str, Interval]:
    """Nominal pass + σ (+ ρ from the batch's motor forces, when it has them and the
    calibration uses them; ``use_forces=False`` leaves them out) + intervals ``(B, T)`` for
    a whole batch (``hpinn predict``, ``hpinn evaluate``).

    With a `Calibration.dataset`, the batch's windows are taken as one shovel (``cases``:
    one label per window where it holds several; consecutive windows of a label), their
    residual fitted in blocks of its ``block_windows`` consecutive windows and the
    intervals are that calibration's (of the case type its statistic Z picks, where the
    calibration has case types); a case with fewer windows gets the per-window ones.
    `dataset_report` also returns the case types."""
    return dataset_report(
        model, batch, calibration, material=material, level=level, chunk_size=chunk_size,
        use_forces=use_forces, cases=cases,
    ).intervals  # fmt: skip


def dataset_report(
    model: nn.Module,
    batch: SequenceBatch,
    calibration: Calibration,
    *,
    material: MaterialConfig | None = None,
    level: float | None = None,
    chunk_size: int = 256,
    use_forces: bool = True,
    cases: Sequence[Any] | None = None,
) -> DatasetIntervals:
    """`dataset_intervals`, with the case type each case (file) was given per gated latent
    (`DatasetIntervals`): a ``"biased"`` type says that the file's motor forces point at a
    latent shift common to its blocks (``hpinn predict`` and ``hpinn evaluate`` report it)."""
    blocked = calibration.dataset
    forces = use_forces and batch.motor_forces is not None
    block = None
    if (
        forces
        and blocked is not None
        and (window_blocks(batch.batch_size, blocked.block_windows, cases) >= 0).any()
    ):
        block = dataset_sensitivities(
            model, batch, blocked.perturbations, material, chunk_size, True,
            blocked.block_windows, cases, window_rho=False,
        )  # fmt: skip
    covered = (
        block is not None
        and block.rho_block is not None
        and all(bool(np.isfinite(v).all()) for v in block.rho_block.values())
    )
    if covered and block is not None:  # every window in a block: no per-window pass needed
        sens = block
    else:
        sens = dataset_sensitivities(
            model, batch, calibration.perturbations, material, chunk_size,
            forces and calibration.uses_residual,
        )  # fmt: skip
    ivs = batch_intervals(
        sens.nominal, sens.sigma, batch, calibration, level, sens.rho,
        None if block is None else block.rho_block, None if block is None else block.sigma,
        None if block is None else block.case_z,
    )  # fmt: skip
    types: dict[str, list[CaseType]] = {}
    if block is not None and block.case_z is not None and blocked is not None:
        for name, gate in blocked.gates.items():
            z = block.case_z.get(name)
            if z is None:
                continue
            for start, _ in _case_runs(batch.batch_size, cases):
                value = float(z[start])
                if math.isfinite(value):
                    kind = "biased" if value > float(gate) else "quiet"
                    types.setdefault(name, []).append(CaseType(kind, value, float(gate)))
    return DatasetIntervals(ivs, types)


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
    measured: Sequence[tuple[npt.ArrayLike, npt.ArrayLike] | None] | None = None,
) -> list[dict[str, Interval]]:
    """Per window, the intervals of its latents (`hpinn.inference.Predictor.predict_intervals`).

    Args:
        model: the predictor's model.
        batch: the padded batch of the windows (``hpinn.inference``'s).
        predictions: the nominal `WindowPrediction` of each window (not recomputed).
        calibration, material, level: as in `batch_intervals`.
        measured: per window, its measured (hoist, crowd) forces (N; NaN: not measured) or
            None; with them (and a calibration with a residual term) the window's intervals
            follow ρ, without them they are the `Calibration.for_unmeasured` ones.

    Raises:
        ValueError: ``measured`` has not one entry per window, or a window's arrays are not
            as long as the window.
    """
    b, t = batch.mask.shape
    nominal: dict[str, FloatArray] = {}
    for name in LATENTS:
        values = [getattr(p, name) for p in predictions]
        if all(v is not None for v in values):
            nominal[name] = _padded_grid(values, t)
    if not nominal:
        return [{} for _ in predictions]
    forces = None
    if measured is not None and calibration.uses_residual:
        forces = _measured_grid(measured, predictions, b, t)
    nominal_forces = _padded_forces(predictions, t)
    found = _sensitivities(model, batch, calibration.perturbations, material, forces,
                           nominal, nominal_forces)  # fmt: skip
    ivs = batch_intervals(nominal, found.sigma, batch, calibration, level, found.rho)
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


def file_intervals(
    model: nn.Module,
    batch: SequenceBatch,
    predictions: Sequence[Any],
    calibration: Calibration,
    *,
    material: MaterialConfig | None = None,
    level: float | None = None,
    measured: Sequence[tuple[npt.ArrayLike, npt.ArrayLike] | None],
) -> list[dict[str, Interval]]:
    """Per window, its intervals with the windows taken as one file (one shovel, one
    material, consecutive whole cycles): `dataset_intervals` on the padded batch with the
    measured forces (NaN where a window or channel is not measured), cut per window
    (`hpinn.inference.Predictor.predict_intervals` with ``one_shovel=True``).

    Raises:
        ValueError: as `window_intervals` for ``measured``.
    """
    b, t = batch.mask.shape
    forces = _measured_grid(measured, predictions, b, t)
    if forces is None:
        return window_intervals(model, batch, predictions, calibration, material=material,
                                level=level)  # fmt: skip
    data = replace(batch, motor_forces=torch.from_numpy(forces).to(batch.depth.dtype))
    ivs = dataset_intervals(model, data, calibration, material=material, level=level)
    out: list[dict[str, Interval]] = []
    for i, p in enumerate(predictions):
        n = p.hoist_force.shape[0]
        out.append(
            {
                k: Interval(v.lower[i, :n].copy(), v.upper[i, :n].copy(), v.level)
                for k, v in ivs.items()
                if getattr(p, k, None) is not None
            }
        )
    return out


def _padded_grid(values: Sequence[FloatArray], t: int) -> FloatArray:
    """Rows of different lengths in a ``(len(values), t)`` zero-padded grid."""
    out = np.zeros((len(values), t))
    for i, v in enumerate(values):
        out[i, : v.shape[0]] = v
    return out


def _padded_forces(predictions: Sequence[Any], t: int) -> FloatArray:
    """The predicted (hoist, crowd) forces of ``predictions``, ``(B, t, 2)``, zero-padded."""
    return np.stack(
        [_padded_grid([getattr(p, c) for p in predictions], t) for c in ("hoist_force",
                                                                          "crowd_force")],
        axis=-1,
    )  # fmt: skip


def _measured_grid(
    measured: Sequence[tuple[npt.ArrayLike, npt.ArrayLike] | None],
    predictions: Sequence[Any],
    b: int,
    t: int,
) -> FloatArray | None:
    if len(measured) != len(predictions):
        raise ValueError(f"measured has {len(measured)} entries for {len(predictions)} windows")
    grid = np.full((b, t, 2), np.nan)
    for i, (m, p) in enumerate(zip(measured, predictions, strict=True)):
        if m is None:
            continue
        for j, channel in enumerate(m):
            if channel is None:
                continue
            arr = np.asarray(channel, dtype=np.float64).reshape(-1)
            if arr.shape[0] != p.steps:
                raise ValueError(
                    f"window {i}: the measured {('hoist', 'crowd')[j]} force has "
                    f"{arr.shape[0]} samples, the window {p.steps}"
                )
            grid[i, : p.steps, j] = arr
    return grid if np.isfinite(grid).any() else None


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
