"""Resumable training state in safe formats: safetensors for tensors, JSON for the rest.

``<out>/state/`` holds

* ``model.safetensors`` – the weights after the last finished epoch,
* ``optimizer.safetensors`` – every tensor of the optimiser state, keyed
  ``state.<param index>.<name>`` (e.g. Adam's ``exp_avg``, ``exp_avg_sq``, ``step``),
* ``averaged.safetensors`` – the moving average of the weights, only with
  ``TrainConfig.weight_average_epochs`` (`hpinn.train._averaging`),
* ``state.json`` – the loop's counters and the optimiser's non-tensor state
  (``param_groups``, scalar entries), written last, atomically: its presence marks a
  complete state.

No pickle anywhere: an interrupted run is resumed from plain tensors and JSON.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

__all__ = ["STATE_DIR", "load_averaged", "load_training_state", "save_training_state"]

STATE_DIR = "state"
_MODEL = "model.safetensors"
_OPTIM = "optimizer.safetensors"
_JSON = "state.json"
_AVERAGED = "averaged.safetensors"


def _flatten_optimizer(
    opt: torch.optim.Optimizer,
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for index, entry in sd["state"].items():
        for name, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{index}.{name}"] = value.detach().cpu().contiguous().clone()
            else:
                scalars.setdefault(str(index), {})[name] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        _, index, name = key.split(".", 2)
        state.setdefault(int(index), {})[name] = value
    for index, entries in meta["scalars"].items():
        state.setdefault(int(index), {}).update(entries)
    return {"state": state, "param_groups": meta["param_groups"]}


def save_training_state(
    out_dir: Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer | None,
    loop: dict[str, Any],
    *,
    extra: dict[str, torch.Tensor] | None = None,
) -> None:
    """Write the resume state of a run under ``out_dir/state`` (``extra``: the averaged
    weights, `hpinn.train._averaging.WeightAverage.tensors`)."""
    d = out_dir / STATE_DIR
    d.mkdir(parents=True, exist_ok=True)
    weights = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    save_file(weights, str(d / _MODEL))
    if extra is not None:
        save_file(extra, str(d / _AVERAGED))
    optim_meta: dict[str, Any] | None = None
    if optimizer is not None:
        tensors, optim_meta = _flatten_optimizer(optimizer)
        save_file(tensors, str(d / _OPTIM))
    payload = {"loop": loop, "optimizer": optim_meta}
    tmp = d / (_JSON + ".tmp")
    tmp.write_text(json.dumps(payload, indent=1, allow_nan=False), encoding="utf-8")
    os.replace(tmp, d / _JSON)


def load_training_state(
    out_dir: Path, model: nn.Module, optimizer: torch.optim.Optimizer | None
) -> dict[str, Any] | None:
    """Restore model and optimiser from ``out_dir/state``; return the loop dict (or None).

    Returns None when there is no complete state (nothing to resume).
    """
    d = out_dir / STATE_DIR
    if not (d / _JSON).is_file():
        return None
    payload = json.loads((d / _JSON).read_text(encoding="utf-8"))
    model.load_state_dict(load_file(str(d / _MODEL)), strict=True)
    if optimizer is not None and payload.get("optimizer") is not None:
        tensors = load_file(str(d / _OPTIM)) if (d / _OPTIM).is_file() else {}
        optimizer.load_state_dict(_unflatten_optimizer(tensors, payload["optimizer"]))
    loop: dict[str, Any] = payload["loop"]
    return loop


def load_averaged(out_dir: Path) -> dict[str, torch.Tensor] | None:
    """The averaged weights of ``out_dir/state`` (None when the run kept none)."""
    path = out_dir / STATE_DIR / _AVERAGED
    return load_file(str(path)) if path.is_file() else None
