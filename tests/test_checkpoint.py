"""Checkpoint format: safetensors + manifest, sha256 verified, no pickle."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torch import nn

from hpinn.checkpoint import (
    FORMAT_VERSION,
    MANIFEST_FILE,
    WEIGHTS_FILE,
    CheckpointError,
    Manifest,
    default_checkpoint_path,
    load_state,
    parse_manifest,
    read_manifest,
    save_checkpoint,
    sha256_bytes,
    verify,
    verify_files,
)


class _Tiny(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(3, 2)
        self.register_buffer("scale", torch.tensor([2.0, 3.0]))


def _save(tmp_path: Path, model: nn.Module | None = None) -> tuple[Path, nn.Module]:
    torch.manual_seed(0)
    model = model or _Tiny()
    path = tmp_path / "ckpt"
    save_checkpoint(
        model,
        path,
        kind="lstm",
        name="tiny",
        version="1",
        architecture={"hidden": 4},
        normalisation={"force_scale": [1.0, 2.0]},
        shovel={"name": "toy", "handle_mass": 1.0},
        material={"name": "sand", "density": 1600.0},
        data_fingerprint="abc",
        metrics={"test": {"hoist_force": {"r2": 0.9}}},
        training={"seed": 0, "epochs": 1},
    )
    return path, model


def test_round_trip_preserves_every_tensor_and_field(tmp_path: Path) -> None:
    path, model = _save(tmp_path)
    assert sorted(p.name for p in path.iterdir()) == [MANIFEST_FILE, WEIGHTS_FILE]
    state = load_state(path)
    original = model.state_dict()
    assert set(state.tensors) == set(original)
    for key, value in original.items():
        assert torch.equal(state.tensors[key], value)
    m = state.manifest
    assert m.kind == "lstm" and m.name == "tiny" and m.format_version == FORMAT_VERSION
    assert m.architecture == {"hidden": 4}
    assert m.metrics["test"]["hoist_force"]["r2"] == 0.9
    assert m.weights_sha256 == sha256_bytes((path / WEIGHTS_FILE).read_bytes())
    assert read_manifest(path / MANIFEST_FILE) == m
    assert verify(path) == m


def test_tampered_weights_name_expected_and_actual_digest(tmp_path: Path) -> None:
    path, _ = _save(tmp_path)
    good = read_manifest(path).weights_sha256
    blob = bytearray((path / WEIGHTS_FILE).read_bytes())
    blob[-1] ^= 0xFF
    (path / WEIGHTS_FILE).write_bytes(bytes(blob))
    actual = sha256_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match=f"expected sha256 {good}, actual {actual}"):
        verify(path)
    with pytest.raises(CheckpointError, match="expected sha256"):
        load_state(path)


def test_manifest_errors_name_the_key(tmp_path: Path) -> None:
    path, _ = _save(tmp_path)
    raw = json.loads((path / MANIFEST_FILE).read_text())
    del raw["kind"]
    raw["format_version"] = 99
    raw["surprise"] = 1
    with pytest.raises(CheckpointError) as info:
        parse_manifest(raw, source="upload")
    text = str(info.value)
    assert "upload" in text and "'kind'" in text and "'format_version'" in text
    assert "'surprise'" in text
    with pytest.raises(CheckpointError, match="not valid UTF-8 JSON"):
        parse_manifest(b"{nope")
    with pytest.raises(CheckpointError, match="64 lower-case hex"):
        parse_manifest({**json.loads((path / MANIFEST_FILE).read_text()), "weights_sha256": "x"})


def test_missing_files_and_not_a_directory(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not a directory"):
        read_manifest(tmp_path / "nowhere")
    path, _ = _save(tmp_path)
    (path / WEIGHTS_FILE).unlink()
    with pytest.raises(CheckpointError, match=f"{WEIGHTS_FILE} is missing"):
        verify(path)


def test_verify_files_in_memory(tmp_path: Path) -> None:
    path, _ = _save(tmp_path)
    manifest_bytes = (path / MANIFEST_FILE).read_bytes()
    weights = (path / WEIGHTS_FILE).read_bytes()
    assert isinstance(verify_files(manifest_bytes, weights), Manifest)
    with pytest.raises(CheckpointError, match="expected sha256"):
        verify_files(manifest_bytes, weights + b"x")
    # a blob whose digest matches but which is not safetensors is still refused
    raw = json.loads(manifest_bytes)
    raw["weights_sha256"] = sha256_bytes(b"not safetensors")
    with pytest.raises(CheckpointError, match="not a valid safetensors"):
        verify_files(raw, b"not safetensors")


def test_overwrite_is_atomic_and_guarded(tmp_path: Path) -> None:
    path, _ = _save(tmp_path)
    first = read_manifest(path).weights_sha256
    torch.manual_seed(1)
    _save(tmp_path, _Tiny())
    assert read_manifest(path).weights_sha256 != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # no temporary left over
    with pytest.raises(CheckpointError, match="exists"):
        save_checkpoint(
            _Tiny(), path, kind="lstm", name="t", version="1", architecture={},
            normalisation={}, shovel={}, material={}, data_fingerprint="", metrics={},
            training={}, overwrite=False,
        )  # fmt: skip


def test_non_json_metadata_is_refused(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="metrics must be JSON-serialisable"):
        save_checkpoint(
            _Tiny(), tmp_path / "c", kind="lstm", name="t", version="1", architecture={},
            normalisation={}, shovel={}, material={}, data_fingerprint="",
            metrics={"r2": float("nan")}, training={},
        )  # fmt: skip


def test_default_checkpoint_path_points_into_the_package() -> None:
    path = default_checkpoint_path()
    assert path.name == "wk55-hpinn"
    assert path.parent.name == "checkpoints" and path.parent.parent.name == "hpinn"
