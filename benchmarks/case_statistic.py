"""How well the case statistic Z separates a wrong material, per block and per file
(issue 10 §2, third round; docs/model.md "Latent intervals" item 6).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/case_statistic.py \
        --cycles 160 --seeds 100,200,300,400,500,600 [--noise 0.1] [--block-windows 40]

For each seed, the seven cases of `benchmarks/latent_intervals.py` (the exact configuration,
masses ×0.9 / ×1.1, sheave ±0.3 m, the material ``face-true``, and the combined case),
``--cycles`` cycles each, are simulated and the shipped checkpoint's residual is fitted over
blocks of ``--block-windows`` cycles (``each+rigid``, `hpinn.uncertainty.dataset_sensitivities`).
Printed per latent: the range of the block statistic Z_b and of the file statistic Z (the
mean of Z_b² over a file's blocks, `hpinn.uncertainty.case_statistic`) for the right- and the
wrong-material cases, and, for the gate ``--gate`` (default: `case_split` of the first seed's
files, what `calibrate` places on them), how many blocks and files fall on the wrong side.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from hpinn.checkpoint import default_checkpoint_path, load_checkpoint
from hpinn.uncertainty import (
    DEFAULT_BLOCK_WINDOWS,
    LATENTS,
    PERTURBATION_SETS,
    case_split,
    dataset_sensitivities,
    window_blocks,
)

WRONG = ("material face-true", "combined")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--cycles", type=int, default=160)
    ap.add_argument("--seeds", default="100,200,300,400,500,600")
    ap.add_argument("--noise", type=float, default=0.1)
    ap.add_argument("--block-windows", type=int, default=DEFAULT_BLOCK_WINDOWS)
    args = ap.parse_args()
    from latent_intervals import simulated  # the same cases and seeds

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    model = load_checkpoint(default_checkpoint_path()).model
    n = args.block_windows
    blocks: dict[str, dict[str, list[list[float]]]] = {
        k: {"right": [], "wrong": []} for k in LATENTS
    }
    files: dict[str, dict[str, list[list[float]]]] = {
        k: {"right": [], "wrong": []} for k in LATENTS
    }
    seeds = [int(s) for s in args.seeds.split(",")]
    for seed in seeds:
        for case, b in simulated(args.cycles, seed, args.noise).items():
            sens = dataset_sensitivities(model, b, PERTURBATION_SETS["each+rigid"],
                                         block_windows=n)  # fmt: skip
            assert sens.rho_block is not None and sens.block_sd is not None
            assert sens.case_z is not None
            mask = b.mask.numpy()
            labels = window_blocks(b.batch_size, n)
            kind = "wrong" if case in WRONG else "right"
            for k in LATENTS:
                zb = []
                for lab in np.unique(labels[labels >= 0]):
                    w = labels == lab
                    num = float(np.sum(sens.rho_block[k][w][mask[w]] ** 2))
                    den = float(np.sum(sens.block_sd[k][w][mask[w]] ** 2))
                    zb.append(math.sqrt(num / den))
                blocks[k][kind].append(zb)
                files[k][kind].append([float(sens.case_z[k][0])])
    for k in LATENTS:  # the first seed's files come first in every list: 5 right, 2 wrong
        ref = [z[0] for z in files[k]["right"][:5]] + [z[0] for z in files[k]["wrong"][:2]]
        gate = case_split(ref)
        print(f"{k}: gate (first seed's 7 files) {gate}")
        for label, table in (("blocks", blocks[k]), ("files", files[k])):
            right = np.concatenate([np.asarray(v) for v in table["right"]])
            wrong = np.concatenate([np.asarray(v) for v in table["wrong"]])
            line = (f"  {label}: right {right.min():.2f}–{right.max():.2f} ({right.size}), "
                    f"wrong {wrong.min():.2f}–{wrong.max():.2f} ({wrong.size})")  # fmt: skip
            if gate is not None:
                above, under = int(np.sum(right > gate)), int(np.sum(wrong <= gate))
                line += (f"; right above the gate {above}/{right.size}, "
                         f"wrong at or under it {under}/{wrong.size}")  # fmt: skip
            print(line)
    print(f"seeds {seeds}, {args.cycles} cycles per case, blocks of {n}, noise {args.noise}; "
          f"wall {time.perf_counter() - t0:.0f} s")  # fmt: skip


if __name__ == "__main__":
    main()
