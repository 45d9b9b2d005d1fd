"""A simulated 2-link planar arm in a vertical plane (closed-form rigid-body dynamics).

Links are uniform rods (mass m_k, length l_k, centre of mass at l_k/2, inertia m_k l_k²/12
about it); q_1 is the angle of link 1 from the horizontal, q_2 that of link 2 relative to
link 1 (rad); gravity g acts along −y. With a = I_1 + I_2 + m_1 c_1² + m_2 (l_1² + c_2²),
b = m_2 l_1 c_2, d = I_2 + m_2 c_2² (c_k = l_k/2):

    H = [[a + 2b cos q_2, d + b cos q_2], [d + b cos q_2, d]]
    c = [−b sin q_2 (2 q̇_1 q̇_2 + q̇_2²),  b sin q_2 q̇_1²]
    g = [(m_1 c_1 + m_2 l_1) g cos q_1 + m_2 c_2 g cos(q_1 + q_2),  m_2 c_2 g cos(q_1 + q_2)]
    τ = H q̈ + c + g                                  (N·m)

Source: M. W. Spong, S. Hutchinson, M. Vidyasagar, *Robot Modeling and Control* (2006),
§7.4 (two-link planar arm). Trajectories are smooth sums of sinusoids with random
amplitudes, frequencies and phases (exact q̇, q̈); ``torque_noise`` adds zero-mean Gaussian
noise of that fraction of each joint's torque standard deviation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hpinn.robot.data import RobotDataset

__all__ = ["TwoLinkArm", "two_link_dataset", "two_link_torque"]


@dataclass(frozen=True)
class TwoLinkArm:
    """Link masses (kg), lengths (m) and gravity (m/s²) of the arm."""

    m1: float = 1.0
    m2: float = 0.6
    l1: float = 0.35
    l2: float = 0.3
    gravity: float = 9.81


def two_link_torque(arm: TwoLinkArm, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """τ ``(N, 2)`` of the module docstring for ``(N, 2)`` joint arrays."""
    c1, c2 = arm.l1 / 2, arm.l2 / 2
    i1, i2 = arm.m1 * arm.l1**2 / 12, arm.m2 * arm.l2**2 / 12
    a = i1 + i2 + arm.m1 * c1**2 + arm.m2 * (arm.l1**2 + c2**2)
    b = arm.m2 * arm.l1 * c2
    d = i2 + arm.m2 * c2**2
    cos2, sin2 = np.cos(q[:, 1]), np.sin(q[:, 1])
    h11, h12, h22 = a + 2 * b * cos2, d + b * cos2, d
    cor1 = -b * sin2 * (2 * qd[:, 0] * qd[:, 1] + qd[:, 1] ** 2)
    cor2 = b * sin2 * qd[:, 0] ** 2
    g = arm.gravity
    g12 = arm.m2 * c2 * g * np.cos(q[:, 0] + q[:, 1])
    g1 = (arm.m1 * c1 + arm.m2 * arm.l1) * g * np.cos(q[:, 0]) + g12
    tau1 = h11 * qdd[:, 0] + h12 * qdd[:, 1] + cor1 + g1
    tau2 = h12 * qdd[:, 0] + h22 * qdd[:, 1] + cor2 + g12
    return np.stack([tau1, tau2], axis=-1)


def two_link_dataset(
    n_trajectories: int,
    *,
    duration: float = 4.0,
    dt: float = 0.01,
    arm: TwoLinkArm | None = None,
    torque_noise: float = 0.0,
    seed: int = 0,
) -> RobotDataset:
    """Random smooth trajectories of the arm and their exact torques (see the module doc)."""
    arm = arm or TwoLinkArm()
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, dt)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("q", "qd", "qdd")}
    ids: list[np.ndarray] = []
    for k in range(n_trajectories):
        q = np.zeros((t.size, 2))
        qd = np.zeros_like(q)
        qdd = np.zeros_like(q)
        for j, centre in enumerate((rng.uniform(-0.5, 0.5), rng.uniform(0.3, 1.8))):
            q[:, j] = centre
            for _ in range(3):
                amp = rng.uniform(0.1, 0.5)
                w = 2 * np.pi * rng.uniform(0.1, 0.8)
                ph = rng.uniform(0, 2 * np.pi)
                q[:, j] += amp * np.sin(w * t + ph)
                qd[:, j] += amp * w * np.cos(w * t + ph)
                qdd[:, j] += -amp * w**2 * np.sin(w * t + ph)
        cols["q"].append(q)
        cols["qd"].append(qd)
        cols["qdd"].append(qdd)
        ids.append(np.full(t.size, f"traj{k:03d}"))
    q, qd, qdd = (np.concatenate(cols[k]) for k in ("q", "qd", "qdd"))
    tau = two_link_torque(arm, q, qd, qdd)
    if torque_noise > 0:
        tau = tau + rng.normal(size=tau.shape) * torque_noise * tau.std(axis=0)
    table = {"trajectory_id": np.concatenate(ids)}
    for name, arr in (("q", q), ("qd", qd), ("qdd", qdd), ("tau", tau)):
        for j in range(2):
            table[f"{name}_{j}"] = arr[:, j]
    return RobotDataset.from_columns(table, source=f"two_link_dataset(seed={seed})")
