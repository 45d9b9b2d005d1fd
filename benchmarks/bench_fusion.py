"""The motion fusion's banded solve before and after the LAPACK rewrite, side by side.

Loads the fusion module of another checkout (``--before DIR``, e.g. the code before the change)
next to this one and times ``fuse_motion`` on one window of 120 and of 4096 samples (2
channels, noisy), alternating the two implementations so that other load on the machine hits
both alike; prints p50 per call and per sample, and the largest difference of the results.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fusion.py --before ../main
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from pathlib import Path
from types import ModuleType

import torch

from hpinn.physics import fusion


def _load(root: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location("fusion_before", root / "hpinn/physics/fusion.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--before", type=Path, required=True, help="checkout of the old code")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    torch.set_num_threads(1)
    before = _load(args.before)
    g = torch.Generator().manual_seed(0)
    print("| samples | before p50 ms | after p50 ms | before µs/sample | after µs/sample "
          "| speed-up | max abs difference |")  # fmt: skip
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for steps in (120, 4096):
        t = torch.arange(steps, dtype=torch.float64) * 0.1
        x = torch.stack([0.5 + 0.3 * torch.sin(0.05 * t), 10 + torch.cos(0.03 * t)], -1)[None]
        noisy = [x * (1 + 0.05 * torch.randn(x.shape, generator=g, dtype=torch.float64))
                 for _ in range(3)]  # fmt: skip
        dt = torch.tensor([0.1], dtype=torch.float64)
        times: dict[str, list[float]] = {"before": [], "after": []}
        out = {}
        for _ in range(args.repeats):
            for name, module in (("before", before), ("after", fusion)):
                t0 = time.perf_counter()
                out[name] = module.fuse_motion(*noisy, dt, window=21)
                times[name].append(time.perf_counter() - t0)
        b, a = (statistics.median(times[k]) * 1e3 for k in ("before", "after"))
        diff = float((out["before"].position - out["after"].position).abs().max())
        print(f"| {steps} | {b:.2f} | {a:.2f} | {b / steps * 1e3:.1f} | {a / steps * 1e3:.1f} "
              f"| {b / a:.0f}x | {diff:.1e} |")  # fmt: skip


if __name__ == "__main__":
    main()
