"""Splitting cycles: the train/test split of a dataset, and the cycles of a training run.

* `make_split` draws a reproducible train/test split (what the simulator records in its
  files, and what `Dataset.train_test` uses for data without one).
* `run_split` gives the (train, validation, test) cycles of a training run
  (`hpinn.train.split_cycles` applies it to a `TrainConfig`): the test cycles follow the
  ``test_split`` rule (`test_split_source`), a seeded subset of at most
  ``max_train_cycles`` training cycles is taken, and ``validation_fraction`` of those is held
  out for early stopping.

Every draw uses numpy's PCG64 generator seeded by the caller's seed; every part keeps the
order of the dataset's cycles except the training and validation cycles of `run_split`,
which are in the order of their seeded shuffle.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, NamedTuple

import numpy as np

from hpinn.data.meta import Split
from hpinn.names import TestSplit

__all__ = ["RunSplit", "SplitSource", "make_split", "run_split", "test_split_source"]

SplitSource = Literal["recorded", "drawn", "none"]


class RunSplit(NamedTuple):
    """The cycle ids of a training run (unpacks as ``train, validation, test``)."""

    train: tuple[str, ...]
    validation: tuple[str, ...]
    test: tuple[str, ...]


def make_split(cycle_ids: Sequence[str], test_fraction: float, seed: int) -> Split:
    """A random train/test split of ``cycle_ids``, reproducible from ``seed``.

    ``round(n · test_fraction)`` cycles (at least one of each part when n ≥ 2) go to the test
    set, drawn with numpy's PCG64 generator; both parts keep the order of ``cycle_ids``.
    """
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must lie in (0, 1), got {test_fraction}")
    n = len(cycle_ids)
    n_test = round(n * test_fraction)
    if n >= 2:
        n_test = min(max(n_test, 1), n - 1)
    chosen = np.random.Generator(np.random.PCG64(seed)).permutation(n)[:n_test]
    is_test = np.zeros(n, dtype=bool)
    is_test[chosen] = True
    ids = [str(c) for c in cycle_ids]
    return Split(
        train=tuple(c for c, t in zip(ids, is_test, strict=True) if not t),
        test=tuple(c for c, t in zip(ids, is_test, strict=True) if t),
    )


def test_split_source(recorded: Split | None, test_split: TestSplit) -> SplitSource:
    """Where a run's test cycles come from: ``"recorded"``, ``"drawn"`` or ``"none"``.

    Args:
        recorded: the dataset's recorded split (None: the file has none).
        test_split: the rule: ``"auto"`` (the recorded split, else drawn), ``"recorded"``
            or ``"none"``.

    Raises:
        ValueError: ``test_split="recorded"`` without a recorded split.
    """
    if test_split == "none":
        return "none"
    if recorded is not None:
        return "recorded"
    if test_split == "recorded":
        raise ValueError(
            "test_split='recorded' but the dataset has no recorded train/test split; use "
            "'auto' (draws test_fraction of the cycles) or 'none' (no test set)"
        )
    return "drawn"


def run_split(
    cycle_ids: Sequence[str],
    recorded: Split | None,
    *,
    test_split: TestSplit,
    test_fraction: float,
    validation_fraction: float,
    max_train_cycles: int | None,
    seed: int,
) -> RunSplit:
    """The (train, validation, test) cycles of a training run (module docstring).

    Test cycles: none (``"none"``), the recorded split's, or — for data without one —
    `make_split` of ``test_fraction`` with ``seed`` (no test cycle for 2 cycles or fewer).
    The training pool is shuffled with the seed ``[seed, 1]``, cut to ``max_train_cycles``,
    and its first ``round(validation_fraction · n)`` cycles (at least 1, at most n − 1) are
    the validation cycles.

    Raises:
        ValueError: fewer than 2 training cycles, or ``test_split="recorded"`` without a
            recorded split.
    """
    source = test_split_source(recorded, test_split)
    train_pool: tuple[str, ...]
    test: tuple[str, ...]
    if source == "none":
        train_pool, test = tuple(str(c) for c in cycle_ids), ()
    elif recorded is not None:
        train_pool, test = tuple(recorded.train), tuple(recorded.test)
    elif len(cycle_ids) > 2:
        drawn = make_split(cycle_ids, test_fraction, seed)
        train_pool, test = drawn.train, drawn.test
    else:
        train_pool, test = tuple(str(c) for c in cycle_ids), ()
    rng = np.random.default_rng([seed, 1])
    order = [train_pool[i] for i in rng.permutation(len(train_pool))]
    if max_train_cycles is not None:
        order = order[:max_train_cycles]
    if len(order) < 2:
        raise ValueError(
            f"{len(order)} training cycle(s): training needs at least 2 (one is held out for "
            "validation); give the dataset more cycles or raise max_train_cycles"
        )
    n_val = min(len(order) - 1, max(1, round(validation_fraction * len(order))))
    return RunSplit(train=tuple(order[n_val:]), validation=tuple(order[:n_val]), test=test)
