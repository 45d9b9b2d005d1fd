"""Column names of the long-form dataset table (conventions §4), with their units.

One row per sample. Every value is in SI units.

========================== ======= ==========================================================
column                     unit    meaning
========================== ======= ==========================================================
``cycle_id``               –       identifier of the dig cycle (integer or string)
``t``                      s       time; strictly increasing and uniform within a cycle
``psi``                    rad     handle angle from the downward vertical (+ toward the bank)
``r``                      m       handle extension, crowd-gear axis O to handle/dipper joint
``psi_dot``, ``r_dot``     rad/s,  joint velocities (optional: computed when absent)
                           m/s
``psi_ddot``, ``r_ddot``   rad/s², joint accelerations (optional: computed when absent)
                           m/s²
``depth``                  m       depth of the teeth below the pile surface (≥ 0)
``hoist_force``            N       hoist-rope tension F_r (optional; absent for prediction)
``crowd_force``            N       crowd force F_h along the handle (optional, with hoist)
``tangential_resistance``  N       true F_t (synthetic data only)
``normal_resistance``      N       true F_n, conventions §2 sign convention (synthetic data only)
``loaded_mass``            kg      true mass m_t inside the dipper (synthetic data only)
``hoist_force_clean``      N       noise-free hoist force (synthetic data only)
``crowd_force_clean``      N       noise-free crowd force (synthetic data only)
========================== ======= ==========================================================

Noise (conventions §4) is applied by the simulator to the positions, velocities, accelerations and
the two motor forces; ``depth``, the latent columns and the ``*_clean`` copies are never noisy,
so metrics can be reported against the noisy targets and against the clean truth.
"""

from __future__ import annotations

from typing import Final

__all__ = [
    "CLEAN_FORCE_COLUMNS",
    "CYCLE_ID",
    "DERIVATIVE_COLUMNS",
    "DERIVATIVE_SOURCES",
    "FLOAT_COLUMNS",
    "FORCE_COLUMNS",
    "LATENT_COLUMNS",
    "REQUIRED_FLOAT_COLUMNS",
    "TIME",
    "UNITS",
]

CYCLE_ID: Final = "cycle_id"
TIME: Final = "t"

#: Numeric columns every dataset must have.
REQUIRED_FLOAT_COLUMNS: Final = ("t", "psi", "r", "depth")
#: Joint derivative columns; each one that is absent is computed from its position column.
DERIVATIVE_COLUMNS: Final = ("psi_dot", "r_dot", "psi_ddot", "r_ddot")
#: For each derivative column: (position column, derivative order).
DERIVATIVE_SOURCES: Final[dict[str, tuple[str, int]]] = {
    "psi_dot": ("psi", 1),
    "r_dot": ("r", 1),
    "psi_ddot": ("psi", 2),
    "r_ddot": ("r", 2),
}
#: Measured motor forces: both present (training/evaluation) or both absent (prediction).
FORCE_COLUMNS: Final = ("hoist_force", "crowd_force")
#: Latent truths, known only for synthetic data.
LATENT_COLUMNS: Final = ("tangential_resistance", "normal_resistance", "loaded_mass")
#: Noise-free copies of the motor forces, synthetic data only (both or neither).
CLEAN_FORCE_COLUMNS: Final = ("hoist_force_clean", "crowd_force_clean")

#: Every numeric column in canonical (file) order.
FLOAT_COLUMNS: Final = (
    "t",
    "psi",
    "r",
    *DERIVATIVE_COLUMNS,
    "depth",
    *FORCE_COLUMNS,
    *LATENT_COLUMNS,
    *CLEAN_FORCE_COLUMNS,
)

UNITS: Final[dict[str, str]] = {
    "t": "s",
    "psi": "rad",
    "r": "m",
    "psi_dot": "rad/s",
    "r_dot": "m/s",
    "psi_ddot": "rad/s^2",
    "r_ddot": "m/s^2",
    "depth": "m",
    "hoist_force": "N",
    "crowd_force": "N",
    "tangential_resistance": "N",
    "normal_resistance": "N",
    "loaded_mass": "kg",
    "hoist_force_clean": "N",
    "crowd_force_clean": "N",
}
