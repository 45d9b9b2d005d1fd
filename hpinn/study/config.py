"""What the study runs (`StudyConfig`) and what it returns (`StudyResult`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["NoiseOptions", "StudyConfig", "StudyResult"]


@dataclass(frozen=True)
class NoiseOptions:
    """The HPINN's own options at one noise level of the noise study.

    Every field but ``noise`` and ``hpinn`` is None (or 0) to keep the study's setting.

    Attributes:
        noise: the noise level a (a fraction, one of `StudyConfig.noise_levels`).
        hpinn: `hpinn.models.HPINNConfig` fields over `StudyConfig.hpinn` at this level
            (e.g. ``{"normal_inputs": "cut"}``).
        epochs, batch_size, lr_schedule, patience: over the study's ``hpinn_epochs``,
            ``batch_size``, ``lr_schedule`` and ``patience`` at this level.
        weight_average_epochs: `hpinn.train.TrainConfig.weight_average_epochs` (0: off).
    """

    noise: float
    hpinn: dict[str, Any] = field(default_factory=dict)
    epochs: int | None = None
    batch_size: int | None = None
    lr_schedule: str | None = None
    patience: int | None = None
    weight_average_epochs: float = 0.0


@dataclass(frozen=True)
class StudyConfig:
    """What the study runs. Defaults are the paper's setting; `quick` is a smoke test.

    Attributes:
        shovel, material: shipped names or config paths (``hpinn.physics.config``).
        n_cycles: cycles per dataset (paper: 1000).
        test_fraction: recorded test share (paper: 200 of 1000).
        duration, dt: cycle duration and sampling interval (s) of the simulator.
        noise_levels: noise amplitudes a (fractions) of the noise study.
        comparison_noise: the noise of the method comparison and sample-efficiency sets.
        sample_sizes: training-cycle counts of the sample-efficiency curve (values above the
            available training cycles are dropped; the largest reuses the full runs).
        data_seed: seed of the simulated datasets.
        train_seed: seed of every training run.
        hpinn_epochs, lstm_epochs: most epochs of a full-size run; patience: early stopping.
        small_epochs_factor: runs on N < full training cycles get up to
            ``min(factor, full/N)`` × the epochs (fewer steps per epoch), still early-stopped.
        batch_size, learning_rate, lr_schedule: as `hpinn.train.TrainConfig`.
        hpinn, lstm, analytical: model config dicts (``{}``: the models' defaults, with
            ``motion_smoothing`` below for the two physics models).
        noise_options: the HPINN's own options at some noise levels (`NoiseOptions`; ()
            by default: the same options at every level). They apply to the noise study's run
            at that level (and so to the comparison's HPINN when it is the comparison noise),
            not to the sample-efficiency runs.
        motion_smoothing: Savitzky–Golay window (s) of the HPINN's and the analytical method's
            motion smoother (``HPINNConfig.motion_smoothing``), the same at every noise level.
        threads: torch threads for the whole study.
    """

    shovel: str = "wk55"
    material: str = "ore"
    n_cycles: int = 1000
    test_fraction: float = 0.2
    duration: float = 12.0
    dt: float = 0.1
    noise_levels: tuple[float, ...] = (0.0, 0.05, 0.10, 0.15, 0.20, 0.25)
    comparison_noise: float = 0.10
    sample_sizes: tuple[int, ...] = (25, 50, 100, 200, 400, 800)
    data_seed: int = 0
    train_seed: int = 0
    hpinn_epochs: int = 200
    lstm_epochs: int = 200
    patience: int = 20
    small_epochs_factor: float = 4.0
    batch_size: int = 32
    learning_rate: float = 1e-3
    lr_schedule: str = "constant"
    hpinn: dict[str, Any] = field(default_factory=dict)
    lstm: dict[str, Any] = field(default_factory=dict)
    analytical: dict[str, Any] = field(default_factory=dict)
    noise_options: tuple[NoiseOptions, ...] = ()
    motion_smoothing: float = 2.0
    threads: int | None = None

    def __post_init__(self) -> None:
        seen: set[float] = set()
        for opt in self.noise_options:
            if not isinstance(opt, NoiseOptions):
                raise ValueError(f"StudyConfig.noise_options holds NoiseOptions, got {opt!r}")
            if opt.noise not in self.noise_levels:
                raise ValueError(
                    f"StudyConfig.noise_options: noise {opt.noise} is not one of the noise "
                    f"levels {self.noise_levels}"
                )
            if opt.noise in seen:
                raise ValueError(f"StudyConfig.noise_options: noise {opt.noise} given twice")
            seen.add(opt.noise)

    def options_at(self, noise: float) -> NoiseOptions | None:
        """The `NoiseOptions` of ``noise`` (None: the study's own options)."""
        return next((o for o in self.noise_options if o.noise == noise), None)

    @classmethod
    def quick(cls) -> StudyConfig:
        """A smoke-test study: every step and output, tiny data and epochs (under a minute)."""
        return cls(
            n_cycles=40,
            noise_levels=(0.0, 0.10, 0.25),
            sample_sizes=(10, 32),
            hpinn_epochs=2,
            lstm_epochs=2,
            patience=2,
            small_epochs_factor=1.0,
            batch_size=16,
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class StudyResult:
    """The study's figures (also written to ``study.json``) and where the outputs are."""

    out: Path
    figures: dict[str, Any]
    files: tuple[Path, ...]
