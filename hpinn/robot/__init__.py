"""The generic Deep Lagrangian Network on any n-joint robot (not the shovel).

A robot dataset is a table, one row per sample, Parquet or CSV, with the columns
``trajectory_id, q_<i>, qd_<i>, qdd_<i>, tau_<i>`` for the joints ``i`` (consecutive integers
from 0 or 1; SI: rad or m, their rates, and N·m or N). `fit_robot` trains the feed-forward
:class:`~hpinn.models.DeLaN` on its inverse dynamics τ = H(q) q̈ + c(q, q̇) + g(q) and writes a
checkpoint of kind ``"robot-delan"``; `evaluate_robot` reports ``tau_mse`` as the DeLaN
reference computes it: the squared torque error summed over the joints, averaged over the
samples. ``hpinn train --model delan`` and ``hpinn evaluate`` use them.

Public API::

    load_robot_dataset(path) -> RobotDataset      RobotDataset.from_columns(columns)
    RobotTrainConfig, fit_robot(config, data, out_dir) -> RobotTrainResult
    load_robot_checkpoint(path) -> RobotDeLaN     evaluate_robot(model, data) -> RobotEvaluation
    two_link_dataset(...)                          a simulated 2-link planar arm (closed form)
"""

from hpinn.robot.data import RobotDataError, RobotDataset, is_robot_table, load_robot_dataset
from hpinn.robot.model import (
    ROBOT_KIND,
    RobotDeLaN,
    RobotEvaluation,
    evaluate_robot,
    load_robot_checkpoint,
)
from hpinn.robot.train import RobotTrainConfig, RobotTrainResult, fit_robot
from hpinn.robot.two_link import TwoLinkArm, two_link_dataset

__all__ = [
    "ROBOT_KIND",
    "RobotDataError",
    "RobotDataset",
    "RobotDeLaN",
    "RobotEvaluation",
    "RobotTrainConfig",
    "RobotTrainResult",
    "TwoLinkArm",
    "evaluate_robot",
    "fit_robot",
    "is_robot_table",
    "load_robot_checkpoint",
    "load_robot_dataset",
    "two_link_dataset",
]
