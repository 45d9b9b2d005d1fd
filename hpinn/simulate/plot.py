"""Figure of one simulated dig cycle: tip path over the pile and every channel over time.

Remake the figure of docs/physics.md with ``hpinn plot-cycle`` (`hpinn.cli.plot_cycle`)::

    hpinn plot-cycle --out docs/img/wk55-cycle.png

The cycle shown is cycle ``--cycle`` (default 0) of the dataset that ``hpinn simulate`` would
write with the same ``--shovel``, ``--material`` and ``--seed`` (clean, 12 s at 0.1 s).
matplotlib is the optional extra ``plot`` (``pip install 'hpinn[plot]'``), imported only
inside `plot_cycle`: the simulator itself never needs it.
"""

from __future__ import annotations

from pathlib import Path

import torch

from hpinn.physics.kinematics import handle_direction
from hpinn.simulate.simulator import (
    BLOCK,
    CycleBlock,
    SimulationConfig,
    block_generator,
    simulate_block,
)

__all__ = ["find_cycle", "plot_cycle"]


def find_cycle(config: SimulationConfig, index: int) -> tuple[CycleBlock, int]:
    """The block holding feasible cycle ``index`` of ``config``'s dataset and its row there."""
    seen = 0
    block_index = 0
    while True:
        block = simulate_block(config, block_generator(config.seed, 0, block_index))
        rows = block.feasible.nonzero().flatten()
        if seen + rows.numel() > index:
            return block, int(rows[index - seen])
        seen += int(rows.numel())
        block_index += 1
        if block_index * BLOCK > 50 * (index + 1) + BLOCK:
            raise RuntimeError(f"cycle {index} not found: too few feasible candidates")


def plot_cycle(block: CycleBlock, row: int, config: SimulationConfig, out: Path) -> Path:
    """Draw cycle ``row`` of ``block`` and save it as a PNG at ``out``."""
    # matplotlib only here: the optional extra `plot`, and slow to import
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.axes import Axes

    shovel, material = config.shovel, config.material
    t = block.t[row].numpy()
    x, y = block.x[row].numpy(), block.y[row].numpy()
    pile = block.pile
    x_grid = torch.linspace(
        float(pile.toe_x[row]) - 0.25 * float(pile.height[row]),
        float(x.max()) + 0.6 * float(pile.height[row]),
        400,
        dtype=torch.float64,
    )
    surface = pile.height_at(x_grid.expand(pile.toe_x.shape[0], -1))[row].numpy()
    floor = float(pile.floor_y)

    fig = plt.figure(figsize=(16, 8.5), constrained_layout=True)
    grid = fig.add_gridspec(2, 3, width_ratios=[1.25, 1.0, 1.0])
    ax = fig.add_subplot(grid[:, 0])
    ax.fill_between(x_grid.numpy(), floor, surface, color="#c9b38f", label="ore pile")
    ax.axhline(floor, color="#6b5b3e", lw=1.0)
    ax.plot(x, y, color="#1f4e9c", lw=2.0, label="tip path (Eq. 16 sextic)")
    ax.plot([x[0]], [y[0]], "o", color="#1f4e9c")
    ax.annotate("B (toe)", (x[0], y[0]), textcoords="offset points", xytext=(-10, -16))
    ax.plot([x[-1]], [y[-1]], "s", color="#1f4e9c")
    ax.annotate("C", (x[-1], y[-1]), textcoords="offset points", xytext=(6, 6))
    ax.plot([0.0], [0.0], "k+", ms=12)
    ax.annotate("O", (0.0, 0.0), textcoords="offset points", xytext=(6, 6))
    ax.plot([shovel.sheave_x], [shovel.sheave_y], "kv")
    ax.annotate("S", (shovel.sheave_x, shovel.sheave_y), textcoords="offset points",
                xytext=(6, 0))  # fmt: skip
    for k in (0, len(t) // 2, len(t) - 1):
        psi, r = block.psi[row, k], block.r[row, k]
        u = handle_direction(psi).numpy()
        back, joint = (float(r) - shovel.handle_length) * u, float(r) * u
        tip = (float(r) + shovel.dipper_length) * u
        ax.plot([back[0], joint[0]], [back[1], joint[1]], color="0.35", lw=3)
        ax.plot([joint[0], tip[0]], [joint[1], tip[1]], color="#b03a2e", lw=4)
        ax.plot([joint[0], shovel.sheave_x], [joint[1], shovel.sheave_y], color="0.6", lw=0.8)
        ax.annotate(f"t={t[k]:.0f} s", (float(tip[0]), float(tip[1])),
                    textcoords="offset points", xytext=(6, -4), fontsize=8)  # fmt: skip
    ax.set_aspect("equal")
    ax.set_xlabel("x toward the bank (m)")
    ax.set_ylabel("y up (m)")
    ax.set_title(
        f"{shovel.name} digging {material.name} (seed {config.seed}): handle grey,\n"
        "dipper red, hoist rope thin, at t = 0, T/2, T"
    )
    ax.legend(loc="upper left")

    def panel(position: tuple[int, int], title: str, unit: str) -> Axes:
        a = fig.add_subplot(grid[position])
        a.set_title(title)
        a.set_xlabel("t (s)")
        a.set_ylabel(unit)
        a.grid(alpha=0.3)
        return a

    a = panel((0, 1), "depth below the pile surface", "m")
    a.plot(t, block.depth[row].numpy(), color="#6b5b3e")
    a = panel((0, 2), "loaded mass", "t")
    a.plot(t, block.loaded_mass[row].numpy() / 1e3, color="#1f7a3a")
    cap = material.density * shovel.dipper_capacity / 1e3
    a.axhline(cap, color="#1f7a3a", ls="--", lw=1.0, label=f"capacity γ·V = {cap:.0f} t")
    a.legend(loc="upper left")
    a = panel((1, 1), "motor forces", "kN")
    a.plot(t, block.hoist_force[row].numpy() / 1e3, label="hoist F_r", color="#1f4e9c")
    a.plot(t, block.crowd_force[row].numpy() / 1e3, label="crowd F_h", color="#b03a2e")
    if shovel.hoist_force_max is not None:
        a.axhline(shovel.hoist_force_max / 1e3, color="#1f4e9c", ls="--", lw=1.0,
                  label="hoist rating")  # fmt: skip
    if shovel.crowd_force_max is not None:
        for sign in (1.0, -1.0):
            a.axhline(sign * shovel.crowd_force_max / 1e3, color="#b03a2e", ls="--", lw=1.0,
                      label="crowd rating (±)" if sign > 0 else None)  # fmt: skip
    a.legend(loc="lower left", fontsize=8)
    a = panel((1, 2), "digging resistance", "kN")
    a.plot(t, block.tangential_resistance[row].numpy() / 1e3, label="F_t (McKyes)",
           color="#7d3c98")  # fmt: skip
    a.plot(t, block.normal_resistance[row].numpy() / 1e3, label="F_n (hidden law)",
           color="#d68910")  # fmt: skip
    a.legend(loc="upper left")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
