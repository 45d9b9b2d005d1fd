"""The perturbation study: latent estimates when the configuration the model is given is wrong.

One dataset is simulated with the TRUE shovel and material (`RobustnessConfig.shovel`, a
material `TRUE_MATERIAL` that is not shipped: γ 2,000 kg/m³, c 4,000 Pa, φ 38°). Each
perturbation replaces the configuration in the file's metadata — what a user believes — and
keeps the samples: handle and dipper masses ×0.9 / ×1.1, the sheave ±0.3 m in x, the
material swapped for the shipped ``ore``, and all of them combined. Every listed model kind is
trained on the perturbed file (same split, same seed) and evaluated on its test cycles
against the truth. A kind with the suffix ``+id`` (``hpinn+id``, ``analytical+id``) is
trained with ``TrainConfig.identify``: on the shovel identified from the training cycles'
samples out of the pile (`hpinn.physics.identify`) instead of the believed one; its row
records the identified numbers. Figures: F_n, F_t and loaded-mass R² (mean per cycle) and
hoist/crowd R² against the clean motor forces. The ``exact`` row is the reference.

``hpinn robustness`` writes ``robustness.json`` and ``robustness.md`` under ``--out``.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from hpinn.names import Identify
from hpinn.physics.config import MaterialConfig, ShovelConfig, load_material, load_shovel

__all__ = [
    "FAMILIES",
    "IDENTIFY_SUFFIX",
    "MATERIAL_SUFFIX",
    "PERTURBATIONS",
    "TRUE_MATERIAL",
    "RobustnessConfig",
    "perturb",
    "run_robustness",
]

IDENTIFY_SUFFIX = "+id"
"""A model kind with this suffix trains on the identified shovel (``TrainConfig.identify``)."""
MATERIAL_SUFFIX = "+idm"
"""A model kind with this suffix trains on the identified shovel and material
(``TrainConfig.identify="shovel+material"``)."""


def _split_kind(kind: str) -> tuple[str, bool | Identify]:
    """(model kind, ``TrainConfig.identify``) of a study kind such as ``hpinn+idm``."""
    if kind.endswith(MATERIAL_SUFFIX):
        return kind.removesuffix(MATERIAL_SUFFIX), "shovel+material"
    if kind.endswith(IDENTIFY_SUFFIX):
        return kind.removesuffix(IDENTIFY_SUFFIX), "shovel"
    return kind, False


TRUE_MATERIAL = MaterialConfig(
    name="face-true", density=2000.0, cohesion=4000.0, internal_friction=0.6632251157578453,
    external_friction=0.3490658503988659, cutting_angle=0.7853981633974483,
    description="the study's true material (38°, 20°, 45°); not shipped",
)  # fmt: skip
"""The material the study's data is simulated with (φ 38°, δ 20°, β 45°)."""


def _masses(k: float) -> Callable[[ShovelConfig], ShovelConfig]:
    return lambda s: replace(s, handle_mass=s.handle_mass * k, dipper_mass=s.dipper_mass * k)


def _sheave(dx: float) -> Callable[[ShovelConfig], ShovelConfig]:
    return lambda s: replace(s, sheave_x=s.sheave_x + dx)


PERTURBATIONS: dict[str, tuple[Callable[[ShovelConfig], ShovelConfig], bool]] = {
    "exact": (lambda s: s, False),
    "masses x0.9": (_masses(0.9), False),
    "masses x1.1": (_masses(1.1), False),
    "sheave +0.3 m": (_sheave(0.3), False),
    "sheave -0.3 m": (_sheave(-0.3), False),
    "material: ore": (lambda s: s, True),
    "combined": (lambda s: _sheave(0.3)(_masses(1.1)(s)), True),
}
"""name -> (shovel transform, swap the material for the shipped 'ore')."""


FAMILIES = ("default", "crowd-first")
"""Trajectory family and F_n law of the study's data (`RobustnessConfig.family`)."""


@dataclass(frozen=True)
class RobustnessConfig:
    """Settings of the perturbation study.

    Attributes:
        shovel: the true shovel (a shipped name).
        n_cycles, noise, seed: of the simulated data.
        kinds: model kinds to train on every perturbed file; the suffix ``+id`` trains on
            the identified shovel (`IDENTIFY_SUFFIX`).
        epochs, patience, threads: of each training run.
        perturbations: names from `PERTURBATIONS`.
        family: the simulated data's trajectory family and F_n law: ``"default"`` (the
            simulator's sextic paths and F_n law) or ``"crowd-first"`` (the second family,
            `hpinn.simulate.families`: minimum-jerk crowd-first paths of varying duration and the
            lip-bearing F_n law, not proportional to F_t).
    """

    shovel: str = "wk55"
    n_cycles: int = 200
    noise: float = 0.05
    seed: int = 0
    kinds: tuple[str, ...] = ("analytical", "hpinn", "analytical+id", "hpinn+id")
    epochs: int = 60
    patience: int = 15
    threads: int | None = 1
    perturbations: tuple[str, ...] = field(default_factory=lambda: tuple(PERTURBATIONS))
    family: str = "default"

    def __post_init__(self) -> None:
        from hpinn.names import TRAINABLE_KINDS

        if self.family not in FAMILIES:
            raise ValueError(f"unknown family {self.family!r}; known: {list(FAMILIES)}")

        unknown = [p for p in self.perturbations if p not in PERTURBATIONS]
        if unknown:
            raise ValueError(f"unknown perturbation(s) {unknown}; known: {list(PERTURBATIONS)}")
        bad = [k for k in self.kinds if _split_kind(k)[0] not in TRAINABLE_KINDS]
        if bad:
            raise ValueError(f"unknown model kind(s) {bad}; known: {list(TRAINABLE_KINDS)}, "
                             f"each optionally with the suffix {IDENTIFY_SUFFIX!r} or "
                             f"{MATERIAL_SUFFIX!r}")  # fmt: skip


def perturb(
    shovel: ShovelConfig, material: MaterialConfig, name: str
) -> tuple[ShovelConfig, MaterialConfig]:
    """The configuration a user believes under perturbation ``name``."""
    transform, swap = PERTURBATIONS[name]
    return transform(shovel), (load_material("ore") if swap else material)


def _r2(block: dict[str, Any], channel: str) -> float | None:
    value = block.get(channel, {}).get("r2")
    return None if value is None else float(value)


def _identified(checkpoint: Path) -> dict[str, Any] | None:
    """The identified numbers of a ``+id`` run's checkpoint (name -> value), else None."""
    from hpinn.checkpoint import read_manifest

    record = read_manifest(checkpoint).training.get("identification")
    if record is None:
        return None
    out: dict[str, Any] = {k: v["value"] for k, v in record["parameters"].items()}
    out["not_identified"] = [k for k, v in record["parameters"].items() if not v["identified"]]
    material = record.get("material")
    if material is not None:  # identify="shovel+material": γ, c, φ (the angles held are flagged)
        for k in ("density", "cohesion", "internal_friction"):
            v = material["parameters"][k]
            out[k] = v["value"]
            if not v["identified"]:
                out["not_identified"].append(k)
    return out


def _simulation(config: RobustnessConfig, shovel: ShovelConfig) -> Any:
    """The `SimulationConfig` of the study's true data (``config.family``)."""
    from hpinn.simulate import SimulationConfig
    from hpinn.simulate.families import other_family_config

    if config.family == "crowd-first":
        return other_family_config(shovel, TRUE_MATERIAL, n_cycles=config.n_cycles,
                                   noise=config.noise, seed=config.seed)  # fmt: skip
    return SimulationConfig(shovel=shovel, material=TRUE_MATERIAL, n_cycles=config.n_cycles,
                            noise=config.noise, seed=config.seed)  # fmt: skip


def run_robustness(
    config: RobustnessConfig, out: str | Path, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Run the study (module docstring); returns and writes the rows."""
    from hpinn.simulate import simulate
    from hpinn.train import IdentificationWarning, TrainConfig, fit

    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    shovel = load_shovel(config.shovel)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.func's first call (2.13)
        data = simulate(_simulation(config, shovel)).dataset
    rows: list[dict[str, Any]] = []
    for name in config.perturbations:
        given_shovel, given_material = perturb(shovel, TRUE_MATERIAL, name)
        believed = data.with_meta(replace(data.meta, shovel=given_shovel, material=given_material))
        for kind in config.kinds:
            t0 = time.perf_counter()
            base, identify = _split_kind(kind)
            cfg = TrainConfig(model_kind=base, epochs=config.epochs, patience=config.patience,
                              threads=config.threads, seed=config.seed,
                              identify=identify)  # fmt: skip
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", IdentificationWarning)  # recorded in the row
                result = fit(cfg, believed, root / "runs" / f"{name.replace(' ', '_')}-{kind}")
            test = result.metrics["test"]["metrics"]
            row = {
                "perturbation": name, "kind": kind,
                "F_n_r2": _r2(test["noisy"], "normal_resistance"),
                "F_t_r2": _r2(test["noisy"], "tangential_resistance"),
                "m_t_r2": _r2(test["noisy"], "loaded_mass"),
                "hoist_r2_clean": _r2(test["clean"], "hoist_force"),
                "crowd_r2_clean": _r2(test["clean"], "crowd_force"),
                "epochs": result.epochs_run, "still_improving": result.still_improving,
                "train_s": time.perf_counter() - t0,
                "identified": _identified(result.checkpoint_path),
            }  # fmt: skip
            rows.append(row)
            log(json.dumps(row))
    summary = {"config": {**config.__dict__, "true_material": TRUE_MATERIAL.to_dict()},
               "rows": rows}  # fmt: skip
    (root / "robustness.json").write_text(json.dumps(summary, indent=1) + "\n", encoding="utf-8")
    (root / "robustness.md").write_text(_markdown(summary) + "\n", encoding="utf-8")
    return summary


def _markdown(summary: dict[str, Any]) -> str:
    def f(x: float | None) -> str:
        return "-" if x is None else f"{x:.3f}"

    c = summary["config"]
    lines = [
        f"Perturbation study: {c['shovel']}, {c.get('family', 'default')} family, "
        f"{c['n_cycles']} cycles, noise {c['noise']}, "
        f"{c['epochs']} epochs (patience {c['patience']}); targets F_n ≥ 0.95, F_t ≥ 0.97, "
        "m_t ≥ 0.97, hoist/crowd ≥ 0.995 (R², clean truth)",
        "",
        "| perturbation | model | F_n R² | F_t R² | m_t R² | hoist R² | crowd R² | identified |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in summary["rows"]:
        lines.append(
            f"| {r['perturbation']} | {r['kind']} | {f(r['F_n_r2'])} | {f(r['F_t_r2'])} | "
            f"{f(r['m_t_r2'])} | {f(r['hoist_r2_clean'])} | {f(r['crowd_r2_clean'])} | "
            f"{_identified_text(r.get('identified'))} |"
        )
    return "\n".join(lines)


def _identified_text(numbers: dict[str, Any] | None) -> str:
    """m_b, m_0 (t) and S (m) of a ``+id`` row; ``*`` marks a number the data left alone."""
    if numbers is None:
        return "-"
    loose = set(numbers.get("not_identified", ()))

    def mark(key: str, text: str) -> str:
        return text + ("*" if key in loose else "")

    m_b, m_0 = numbers["handle_mass"] / 1e3, numbers["dipper_mass"] / 1e3
    s_x, s_y = numbers["sheave_x"], numbers["sheave_y"]
    masses = f"m_b {mark('handle_mass', f'{m_b:.1f} t')}, m_0 {mark('dipper_mass', f'{m_0:.1f} t')}"
    text = f"{masses}, S ({mark('sheave_x', f'{s_x:.2f}')}, {mark('sheave_y', f'{s_y:.2f}')}) m"
    if "density" in numbers:
        gamma, c = numbers["density"], numbers["cohesion"] / 1e3
        phi = math.degrees(numbers["internal_friction"])
        text += (f"; γ {mark('density', f'{gamma:.0f}')} kg/m³, c {mark('cohesion', f'{c:.2f}')} "
                 f"kPa, φ {mark('internal_friction', f'{phi:.1f}')}°")  # fmt: skip
    return text
