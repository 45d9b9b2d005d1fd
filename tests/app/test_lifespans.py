"""The lifespan count shared by the app's background services: the last run to leave closes,
a new run reopens."""

from __future__ import annotations

from app.core.lifespans import LifespanCount


def test_only_the_last_run_closes_and_a_new_one_reopens() -> None:
    life = LifespanCount()
    life.enter()
    life.enter()
    assert not life.leave() and not life.closed  # one run still open
    assert life.leave() and life.closed
    life.enter()
    assert not life.closed
    assert life.leave()


def test_a_leave_without_enter_closes_and_never_goes_negative() -> None:
    life = LifespanCount()
    assert life.leave() and life.closed
    life.enter()
    assert life.leave()  # one enter after the stray leave is the last again
