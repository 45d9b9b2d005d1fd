"""Physics of the electric cable shovel: pure, typed, batched torch functions (no nn.Module).

Modules: ``config`` (shovel and material files), ``kinematics``, ``dynamics`` (conventions §2,
Eq. 17), ``soil`` (McKyes trial wedge, Eqs. 2-5), ``differentiate`` (central-difference
differentiator), ``energy`` (power balance with a growing load), ``loading`` (loaded mass from
the swept volume), ``friction`` (drive friction law and drive speeds), ``sensor`` (exact
first-order sensor lag). See docs/physics.md for the equations as implemented.

Inference of short windows: without a graph (``torch.inference_mode``/``no_grad``) and on small
CPU inputs, ``dynamics.motion_terms``, ``soil.mckyes_total``, the motion fusion and the plain
differences of ``differentiate`` run their arithmetic in NumPy (``_tensor.numpy_path``; eager
dispatch dominates there), returning the same tensors to float rounding; with a graph, or above
the size limit, the torch path runs.
"""

from hpinn.physics.config import (
    SHIPPED_MATERIALS,
    SHIPPED_SHOVELS,
    ConfigError,
    MaterialConfig,
    ShovelConfig,
    load_material,
    load_shovel,
)
from hpinn.physics.differentiate import (
    Derivatives,
    derivatives,
    differentiate,
    smooth,
    stencil_table,
)
from hpinn.physics.dynamics import (
    MotorForces,
    ShovelMasses,
    coriolis,
    gravity_torque,
    inertia_about_o,
    inertia_derivative,
    inverse_dynamics,
    kinetic_energy,
    load_gain_force,
    mass_matrix,
    mass_matrix_load_derivative,
    motor_forces_from_generalized,
    motor_forces_from_motion,
    motor_generalized_force,
    potential_energy,
    resistance_generalized_force,
)
from hpinn.physics.energy import PowerBalance, load_gain_power, mechanical_energy, power_balance
from hpinn.physics.friction import DriveSpeeds, drive_friction, drive_speeds
from hpinn.physics.kinematics import (
    Joints,
    VelocityFrame,
    bail_jacobian,
    bail_point,
    crowd_jacobian,
    handle_direction,
    handle_normal,
    joints_from_tip,
    point_generalized_force,
    point_jacobian,
    rope_angle,
    rope_direction,
    tip_jacobian,
    tip_position,
    tip_velocity,
    velocity_frame,
)
from hpinn.physics.loading import LoadedMass, loaded_mass, saturate, swept_volume_rate
from hpinn.physics.power import (
    CycleEnergy,
    RopeMotion,
    crowd_power,
    cycle_energy,
    hoist_power,
    rope_length,
    rope_motion,
    rope_payout_speed,
)
from hpinn.physics.sensor import first_order_lag
from hpinn.physics.soil import (
    MaterialParameters,
    McKyesFactors,
    McKyesForces,
    TrialWedgeSearch,
    admissible_failure_angle_max,
    mckyes_factors,
    mckyes_forces_at,
    mckyes_resistance,
)

__all__ = [
    "SHIPPED_MATERIALS",
    "SHIPPED_SHOVELS",
    "ConfigError",
    "CycleEnergy",
    "Derivatives",
    "DriveSpeeds",
    "Joints",
    "LoadedMass",
    "MaterialConfig",
    "MaterialParameters",
    "McKyesFactors",
    "McKyesForces",
    "MotorForces",
    "PowerBalance",
    "RopeMotion",
    "ShovelConfig",
    "ShovelMasses",
    "TrialWedgeSearch",
    "VelocityFrame",
    "admissible_failure_angle_max",
    "bail_jacobian",
    "bail_point",
    "coriolis",
    "crowd_jacobian",
    "crowd_power",
    "cycle_energy",
    "derivatives",
    "differentiate",
    "drive_friction",
    "drive_speeds",
    "first_order_lag",
    "gravity_torque",
    "handle_direction",
    "handle_normal",
    "hoist_power",
    "inertia_about_o",
    "inertia_derivative",
    "inverse_dynamics",
    "joints_from_tip",
    "kinetic_energy",
    "load_gain_force",
    "load_gain_power",
    "load_material",
    "load_shovel",
    "loaded_mass",
    "mass_matrix",
    "mass_matrix_load_derivative",
    "mckyes_factors",
    "mckyes_forces_at",
    "mckyes_resistance",
    "mechanical_energy",
    "motor_forces_from_generalized",
    "motor_forces_from_motion",
    "motor_generalized_force",
    "point_generalized_force",
    "point_jacobian",
    "potential_energy",
    "power_balance",
    "resistance_generalized_force",
    "rope_angle",
    "rope_direction",
    "rope_length",
    "rope_motion",
    "rope_payout_speed",
    "saturate",
    "smooth",
    "stencil_table",
    "swept_volume_rate",
    "tip_jacobian",
    "tip_position",
    "tip_velocity",
    "velocity_frame",
]
