"""Synthetic dig cycles of an electric cable shovel (the paper's §4.1 dataset, generalised).

`simulate(SimulationConfig(...))` draws random ore piles and sixth-order polynomial tip paths
(Eq. 16) from the bank toe to the crest, runs them through the physics of `hpinn.physics`
(inverse kinematics, McKyes resistance, swept-volume loading, inverse dynamics with the growing
load), adds a hidden normal-resistance law, rejects cycles that break the shovel's drive limits
and adds measurement noise. The result is a validated `hpinn.data.Dataset`.

The hidden law lives in the private module ``hpinn.simulate._hidden``; nothing outside this
package may import it (models must learn F_n, not read it).
`hpinn.simulate.families` adds a second family (crowd-first minimum-jerk paths of varying
duration, the lip-bearing F_n law; ``other_family_config`` builds its configuration); the
models may not import it either (the import-linter contract covers the whole package).
"""

from hpinn.simulate.feasibility import CHECKS, DRIVE_QUANTITIES, DriveReport
from hpinn.simulate.noise import NOISY_COLUMNS, apply_noise
from hpinn.simulate.scene import PileSurface, SceneConfig, reach
from hpinn.simulate.simulator import (
    BLOCK,
    GENERATOR_VERSION,
    CycleBlock,
    SimulationConfig,
    SimulationError,
    SimulationResult,
    block_generator,
    simulate,
    simulate_block,
)
from hpinn.simulate.trajectory import TipTrajectory, fit_sextic

__all__ = [
    "BLOCK",
    "CHECKS",
    "DRIVE_QUANTITIES",
    "GENERATOR_VERSION",
    "NOISY_COLUMNS",
    "CycleBlock",
    "DriveReport",
    "PileSurface",
    "SceneConfig",
    "SimulationConfig",
    "SimulationError",
    "SimulationResult",
    "TipTrajectory",
    "apply_noise",
    "block_generator",
    "fit_sextic",
    "reach",
    "simulate",
    "simulate_block",
]
