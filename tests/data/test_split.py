"""hpinn.data.split: reproducible, disjoint splits of the cycles."""

from __future__ import annotations

import pytest

from hpinn.data import Split, make_split, run_split
from hpinn.data import split as splitting

IDS = tuple(str(i) for i in range(30))


def _run(**kw: object) -> tuple[tuple[str, ...], ...]:
    args: dict[str, object] = dict(
        test_split="auto", test_fraction=0.2, validation_fraction=0.25, max_train_cycles=None,
        seed=4,
    )  # fmt: skip
    args.update(kw)
    recorded = args.pop("recorded", None)
    return tuple(run_split(args.pop("ids", IDS), recorded, **args))


def test_make_split_parts_are_disjoint_cover_every_cycle_and_keep_the_order() -> None:
    for n in (2, 3, 10, 31):
        ids = [f"c{i}" for i in range(n)]
        for seed in range(5):
            s = make_split(ids, 0.3, seed)
            assert not set(s.train) & set(s.test)
            assert sorted(s.train + s.test) == sorted(ids)
            assert list(s.train) == [c for c in ids if c in s.train]  # dataset order kept
            assert 1 <= len(s.test) <= n - 1


def test_run_split_never_trains_or_validates_on_test_cycles_and_is_reproducible() -> None:
    for seed in range(6):
        train, val, test = _run(seed=seed)
        assert len(test) == 6 and len(val) == 6 and len(train) == 18
        assert not (set(train) & set(val)) and not (set(train) | set(val)) & set(test)
        assert set(train) | set(val) | set(test) == set(IDS)
        assert _run(seed=seed) == (train, val, test)
    assert _run(seed=0) != _run(seed=1)


def test_run_split_uses_the_recorded_split_and_caps_the_training_cycles() -> None:
    recorded = Split(train=IDS[:24], test=IDS[24:])
    train, val, test = _run(recorded=recorded)
    assert test == IDS[24:] and set(train) | set(val) == set(IDS[:24])
    few_train, few_val, _ = _run(recorded=recorded, max_train_cycles=5)
    assert len(few_train) + len(few_val) == 5 and set(few_train + few_val) <= set(IDS[:24])
    assert len(few_val) == 1  # round(0.25 · 5) = 1


def test_run_split_rules_for_the_test_cycles() -> None:
    train, val, test = _run(test_split="none", recorded=Split(train=IDS[:24], test=IDS[24:]))
    assert test == () and len(train) + len(val) == 30
    assert _run(ids=("a", "b"))[2] == ()  # 2 cycles: no test cycle drawn
    assert splitting.test_split_source(None, "auto") == "drawn"
    assert splitting.test_split_source(Split(train=("a",), test=()), "auto") == "recorded"
    with pytest.raises(ValueError, match="no recorded train/test split"):
        _run(test_split="recorded")
    with pytest.raises(ValueError, match="at least 2"):
        _run(ids=("a", "b"), max_train_cycles=1)


def test_a_drawn_test_set_is_make_splits() -> None:
    """The run draws its test cycles as the simulator's files record them."""
    assert _run(seed=9)[2] == make_split(IDS, 0.2, 9).test
