"""hpinn.case_history: a shovel's streamed windows typed like its file (issue 10 §2)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from hpinn.case_history import CaseHistory, shovel_intervals
from hpinn.checkpoint import default_checkpoint_path, set_uncertainty
from hpinn.inference import Predictor, WindowInput, WindowPrediction
from hpinn.types import SequenceBatch
from hpinn.uncertainty import (
    LATENTS,
    MATERIAL_EACH,
    Calibration,
    CaseType,
    Interval,
    ResidualStats,
    calibrate,
    concatenate_batches,
    dataset_report,
    window_intervals,
)
from tests.test_uncertainty import _toy_files, _ToyModel

FT = "tangential_resistance"
BLOCK = 10
Toy = tuple[_ToyModel, Calibration, list[SequenceBatch]]


@pytest.fixture(scope="module")
def toy() -> Toy:
    """The toy at 30 % force noise with case types (blocks of 10, as in
    `tests/test_uncertainty.py`), and five held-out files of 40 cycles (3 right, 2 wrong)."""
    model = _ToyModel()
    files, names = _toy_files(model, 40, 10, 0.3)
    groups = [n for n, b in zip(names, files, strict=True) for _ in range(b.batch_size)]
    cal = calibrate(model, concatenate_batches(files), perturbations=MATERIAL_EACH,
                    groups=groups, block_windows=BLOCK,
                    dataset_perturbations=MATERIAL_EACH)  # fmt: skip
    assert cal.dataset is not None and FT in cal.dataset.gates
    test, _ = _toy_files(model, 40, 50, 0.3)
    return model, cal, test


def _predictions(model: _ToyModel, batch: SequenceBatch) -> list[WindowPrediction]:
    out = model(batch)
    return [
        WindowPrediction(
            hoist_force=out.hoist_force[i].double().numpy(),
            crowd_force=out.crowd_force[i].double().numpy(),
            tangential_resistance=out.tangential_resistance[i].double().numpy(),
            normal_resistance=out.normal_resistance[i].double().numpy(),
            loaded_mass=out.loaded_mass[i].double().numpy(),
        )
        for i in range(batch.batch_size)
    ]


Streamed = list[tuple[dict[str, Interval], dict[str, CaseType]]]


def _stream(
    model: _ToyModel, cal: Calibration, data: SequenceBatch, history: CaseHistory
) -> tuple[Streamed, list[WindowPrediction], np.ndarray]:
    """Each window of ``data`` alone through `shovel_intervals`, in order."""
    assert data.motor_forces is not None
    forces = data.motor_forces.double().numpy()
    preds = _predictions(model, data)
    out: Streamed = []
    for i in range(data.batch_size):
        got = shovel_intervals(model, data.select([i]), [preds[i]], cal,
                               measured=[(forces[i, :, 0], forces[i, :, 1])],
                               histories=[history])  # fmt: skip
        out.append((got.intervals[0], got.case_types[0]))
    return out, preds, forces


def test_streaming_a_file_gives_its_per_file_type_and_intervals(toy: Toy) -> None:
    """Each held-out file streamed one window at a time: once the history holds the file's
    4 blocks, its Z is the per-file Z (`dataset_report`), its type the per-file type, and
    the last window's intervals are the per-file ones; from the 10th window on (one
    block) every window is typed, before it none is."""
    model, cal, files = toy
    assert cal.dataset is not None
    kinds = []
    for data in files:
        history = CaseHistory.for_calibration(cal)
        streamed, _, _ = _stream(model, cal, data, history)
        assert history.blocks == 4 and history.pending == 0 and history.windows == 40
        report = dataset_report(model, data, cal)
        for name in cal.dataset.gates:
            [per_file] = report.case_types[name]
            z = history.z(name)
            assert z == pytest.approx(per_file.z, rel=1e-9), name
            last = streamed[-1][1][name]
            assert last.kind == per_file.kind and last.gate == per_file.gate
            np.testing.assert_allclose(streamed[-1][0][name].upper,
                                       report.intervals[name].upper[-1], rtol=1e-9)  # fmt: skip
            np.testing.assert_allclose(streamed[-1][0][name].lower,
                                       report.intervals[name].lower[-1], rtol=1e-9,
                                       atol=1e-9)  # fmt: skip
        assert all(not types for _, types in streamed[: BLOCK - 1])
        assert all(set(types) == set(cal.dataset.gates) for _, types in streamed[BLOCK - 1 :])
        kinds.append(streamed[-1][1][FT].kind)
    assert kinds == ["quiet"] * 3 + ["biased"] * 2  # the streams are told apart


def test_fewer_than_a_block_keeps_the_per_window_intervals(toy: Toy) -> None:
    """The first 9 windows of a stream get exactly the per-window intervals
    (`window_intervals`, as without a history); the 10th its type's, which for the right
    material's F_t is a fraction of the per-window width."""
    model, cal, files = toy
    data = files[0]
    streamed, preds, forces = _stream(model, cal, data, CaseHistory.for_calibration(cal))
    for i in range(BLOCK):
        [alone] = window_intervals(model, data.select([i]), [preds[i]], cal,
                                   measured=[(forces[i, :, 0], forces[i, :, 1])])  # fmt: skip
        for name in LATENTS:
            if i < BLOCK - 1:
                np.testing.assert_array_equal(streamed[i][0][name].upper, alone[name].upper)
            else:
                width = float(np.mean(streamed[i][0][FT].upper - streamed[i][0][FT].lower))
                wide = float(np.mean(alone[FT].upper - alone[FT].lower))
                assert streamed[i][1][FT].kind == "quiet" and width < 0.5 * wide, (width, wide)


def _random_stats(
    rng: np.random.Generator, n: int, k: int
) -> tuple[ResidualStats, dict[str, np.ndarray]]:
    x = rng.standard_normal((n, 30, 2, k))
    r = rng.standard_normal((n, 30, 2)) + x[..., 0] * 0.3
    j = rng.standard_normal((n, 30, k))
    stats = ResidualStats(
        np.einsum("btck,btcl->bckl", x, x), np.einsum("btck,btc->bck", x, r),
        np.einsum("btc,btc->bc", r, r), np.full((n, 2), 30.0), np.ones(n, dtype=bool),
    )  # fmt: skip
    return stats, {"y": np.einsum("btk,btl->bkl", j, j)}


def test_history_memory_is_bounded_and_keeps_the_last_blocks() -> None:
    """A stream of 10 blocks in a history of at most 2: its arrays stay the size they had
    after the first window, it holds 2 blocks, and its Z is the Z of the last two blocks
    alone. A window without a measured sample counts for nothing; another K is refused."""
    rng = np.random.default_rng(3)
    k = 3
    stats, grams = _random_stats(rng, 10 * BLOCK, k)
    history = CaseHistory(BLOCK, k, max_blocks=2)
    sizes = []
    for i in range(10 * BLOCK):
        history.add(stats.select([i]), {"y": grams["y"][i : i + 1]})
        sizes.append(history.nbytes)
        if i == BLOCK - 2:
            assert history.z("y") is None  # no whole block yet
    assert len(set(sizes)) == 1 and history.blocks == 2 and history.windows == 10 * BLOCK
    last = CaseHistory(BLOCK, k, max_blocks=2)
    tail = np.arange(8 * BLOCK, 10 * BLOCK)
    last.add(stats.select(tail), {"y": grams["y"][tail]})
    assert history.z("y") == pytest.approx(last.z("y"), rel=1e-12)
    everything = CaseHistory(BLOCK, k, max_blocks=10)
    everything.add(stats, grams)
    assert everything.z("y") != pytest.approx(history.z("y"), rel=1e-6)
    unmeasured = stats.select([0])._replace(measured=np.zeros(1, dtype=bool))
    history.add(unmeasured, {"y": grams["y"][:1]})
    assert history.windows == 10 * BLOCK and history.pending == 0
    with pytest.raises(ValueError, match="directions"):
        history.add(*_random_stats(rng, 1, k + 1))


def typed_calibration() -> Calibration:
    """A hand-made calibration with case types, blocks of 2 windows: per window q̂ = 3, the
    quiet type q̂ = 0.5 (the gates are high: every shovel is quiet), the biased one 5."""
    floors = {k: 1.0 for k in LATENTS}
    fallback = Calibration(level=0.9, floors=floors, quantiles={k: {"0.9": 3.0} for k in LATENTS})
    biased = Calibration(level=0.9, floors=floors, quantiles={k: {"0.9": 5.0} for k in LATENTS},
                         block_windows=2)  # fmt: skip
    dataset = Calibration(level=0.9, floors=floors, quantiles={k: {"0.9": 0.5} for k in LATENTS},
                          unmeasured=fallback, block_windows=2, biased=biased,
                          gates={k: 1e9 for k in LATENTS})  # fmt: skip
    return Calibration(level=0.9, floors=floors, quantiles={k: {"0.9": 3.0} for k in LATENTS},
                       unmeasured=fallback, dataset=dataset)  # fmt: skip


def test_predictor_with_histories_types_a_shovel_after_one_block(tmp_path: Path) -> None:
    """`Predictor.predict(..., histories=...)`: two shovels' windows interleaved in one call
    and across calls; each shovel's windows are typed from its own block on (blocks of 2
    here), and until then get the per-window intervals (as without histories)."""

    ckpt = tmp_path / "ck"
    shutil.copytree(default_checkpoint_path(), ckpt)
    cal = typed_calibration()
    set_uncertainty(ckpt, cal.to_dict())
    pred = Predictor.from_checkpoint(ckpt)
    s = np.linspace(0.0, 1.0, 50)
    windows = [
        WindowInput(psi=0.3 + 0.5 * s, r=9.5 + (1.5 + 0.1 * i) * s,
                    depth=np.sin(np.pi * s) * (1.5 + 0.1 * i), dt=0.1)
        for i in range(3)
    ]  # fmt: skip
    plain = pred.predict(windows)
    measured = [(p.hoist_force * 1.05, p.crowd_force * 0.97) for p in plain]
    a, b = CaseHistory.for_calibration(cal), CaseHistory.for_calibration(cal)
    first = pred.predict(windows[:2], intervals=True, measured=measured[:2], histories=[a, b])
    alone = pred.predict(windows[:2], intervals=True, measured=measured[:2])
    for got, ref in zip(first, alone, strict=True):
        assert got.case_types is None and got.intervals and ref.intervals
        np.testing.assert_allclose(got.intervals[FT].upper, ref.intervals[FT].upper, rtol=1e-6)
    [second] = pred.predict(windows[2:], intervals=True, measured=measured[2:], histories=[a])
    assert second.case_types is not None and second.case_types[FT].kind == "quiet"
    assert a.blocks == 1 and b.blocks == 0 and b.pending == 1
    [ref] = pred.predict(windows[2:], intervals=True, measured=measured[2:])
    assert second.intervals and ref.intervals
    assert not np.allclose(second.intervals[FT].upper, ref.intervals[FT].upper)
    [unmeasured] = pred.predict(windows[2:], intervals=True, histories=[b])
    assert unmeasured.case_types is None and b.pending == 1  # no forces: not counted
    with pytest.raises(ValueError, match="histories"):
        pred.predict(windows[:2], intervals=True, measured=measured[:2], histories=[a])
