"""hpinn.data.batching: padding to a masked batch and completing derivatives."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from hpinn.data import Dataset, DatasetMeta, complete_derivatives, padded_batch
from hpinn.data.batching import BATCH_COLUMNS, pad_index
from hpinn.inference import WindowInput, _make_batch, _validate
from tests.data._tables import make_columns


def _flat(lengths: list[int], seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    total = sum(lengths)
    return {name: rng.normal(size=total) for name in BATCH_COLUMNS}


def test_pad_index_repeats_the_last_row_and_masks_exactly_the_real_steps() -> None:
    lengths = np.array([3, 5, 1], dtype=np.int64)
    starts = np.array([0, 3, 8], dtype=np.int64)
    index, mask = pad_index(starts, lengths)
    assert index.tolist() == [[0, 1, 2, 2, 2], [3, 4, 5, 6, 7], [8, 8, 8, 8, 8]]
    assert mask.tolist() == [
        [True, True, True, False, False],
        [True] * 5,
        [True, False, False, False, False],
    ]
    empty_index, empty_mask = pad_index(np.zeros(0, np.int64), np.zeros(0, np.int64))
    assert empty_index.shape == (0, 0) and empty_mask.shape == (0, 0)


def test_padded_batch_puts_each_sequence_in_its_row_and_pads_with_its_last_sample() -> None:
    lengths = [4, 7, 3]
    flat = _flat(lengths)
    starts = np.array([0, 4, 11], dtype=np.int64)
    dts = np.array([0.1, 0.2, 0.05])
    batch = padded_batch(flat, starts, np.array(lengths), dts, dtype=torch.float64)
    assert batch.q.shape == (3, 7, 2) and batch.mask.dtype == torch.bool
    assert batch.mask.sum(dim=1).tolist() == lengths
    for b, (a, n) in enumerate(zip(starts.tolist(), lengths, strict=True)):
        psi = flat["psi"][a : a + n]
        assert batch.q[b, :n, 0].numpy() == pytest.approx(psi, abs=0)
        assert (batch.q[b, n:, 0].numpy() == psi[-1]).all()  # padding: last sample repeated
        assert batch.qdd[b, :n, 1].numpy() == pytest.approx(flat["r_ddot"][a : a + n], abs=0)
        assert batch.depth[b, :n].numpy() == pytest.approx(flat["depth"][a : a + n], abs=0)
    assert batch.dt.tolist() == dts.tolist()
    assert batch.motor_forces is None and batch.loaded_mass is None
    with pytest.raises(ValueError, match="floating dtype"):
        padded_batch(flat, starts, np.array(lengths), dts, dtype=torch.int64)


def test_padded_batch_includes_optional_channels_only_when_present() -> None:
    flat = _flat([3, 3])
    flat.update(hoist_force=np.arange(6.0), crowd_force=-np.arange(6.0), loaded_mass=np.ones(6))
    batch = padded_batch(flat, np.array([0, 3]), np.array([3, 3]), np.array([0.1, 0.1]))
    assert batch.motor_forces is not None and batch.motor_forces[1, :, 1].tolist() == [-3, -4, -5]
    assert batch.loaded_mass is not None and batch.tangential_resistance is None
    flat.pop("crowd_force")  # one of a pair: the pair is absent
    assert padded_batch(flat, np.array([0]), np.array([3]), np.array([0.1])).motor_forces is None


def test_complete_derivatives_matches_the_analytic_derivatives() -> None:
    # x(t) = sin(ω t): the central differences are second-order accurate
    for dt in (0.02, 0.01):
        t = np.arange(400) * dt
        omega = 1.3
        arrays = {"psi": np.sin(omega * t), "r": 2.0 + np.cos(omega * t)}
        (done,) = complete_derivatives([arrays], [dt])
        interior = slice(1, -1)
        err1 = np.abs(done["psi_dot"] - omega * np.cos(omega * t))[interior].max()
        err2 = np.abs(done["r_ddot"] + omega**2 * np.cos(omega * t))[interior].max()
        # the leading error terms: ω³Δt²/6 (first), ω⁴Δt²/12 (second derivative)
        assert err1 <= omega**3 * dt**2 / 6 * 1.01
        assert err2 <= omega**4 * dt**2 / 12 * 1.01
        assert abs(done["psi_dot"][0] - omega) < omega**3 * dt**2  # one-sided end, O(Δt²)


def test_complete_derivatives_of_a_mixed_batch_equal_each_sequence_alone() -> None:
    rng = np.random.default_rng(3)
    seqs = [{"psi": rng.normal(size=n), "r": rng.normal(size=n)} for n in (9, 20, 9, 5)]
    seqs[1]["r_dot"] = np.full(20, 7.0)  # given: kept, and not computed
    dts = [0.1, 0.1, 0.2, 0.1]
    together = complete_derivatives(seqs, dts)
    assert together[1]["r_dot"] is seqs[1]["r_dot"]
    for seq, dt, got in zip(seqs, dts, together, strict=True):
        (alone,) = complete_derivatives([seq], [dt])
        assert set(got) == {"psi", "r", "psi_dot", "r_dot", "psi_ddot", "r_ddot"}
        assert all(np.array_equal(alone[k], got[k]) for k in alone)
    assert complete_derivatives([], []) == []


def test_dataset_and_prediction_windows_batch_the_same_way(meta: DatasetMeta) -> None:
    """The shared path: a dataset's cycles and the same samples sent as prediction windows
    (derivatives missing in both) give the same padded batch."""
    columns = make_columns(lengths=(5, 9, 4), dts=(0.1, 0.1, 0.2), derivatives=False)
    data = Dataset.from_frame(columns, replace(meta, split=None))
    from_file = data.to_batch(dtype=torch.float64)
    windows = [
        WindowInput(psi=c["psi"], r=c["r"], depth=c["depth"], dt=c.dt) for c in data.cycles()
    ]
    from_windows = _make_batch([_validate(w, i) for i, w in enumerate(windows)], torch.float64)
    for name in ("q", "qd", "qdd", "depth", "dt", "mask"):
        assert torch.equal(getattr(from_file, name), getattr(from_windows, name)), name
