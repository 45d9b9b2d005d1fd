"""The case histories of the shovels that stream windows to this process (issue 10 §2).

A mine sends one window per request; per file, the latent intervals take a case type
("quiet"/"biased") from blocks of 40 of one shovel's cycles (docs/model.md "Latent
intervals", item 7). Where a request asks for intervals and a window has a ``shovel_id``
and measured motor forces (``hoist_force`` and/or ``crowd_force``), the service keeps one
`hpinn.case_history.CaseHistory` per (model version, ``shovel_id``) and passes it to the
model (``Predictor.predict_intervals(..., histories=...)``): once that shovel has sent one
block of measured windows to this version, its windows get their case type's interval
(reported in ``<latent>_interval.case_type`` and ``case_z``); before, the per-window one.

The histories live in this process's memory (`SHOVEL_CASES`): at most
`MAX_SHOVEL_HISTORIES` of them, the least recently used dropped first, each of fixed size
(one block of window statistics, ~50 kB with the default calibration). A restart, or a
request served by another worker process, starts that shovel's history empty (its windows
get the per-window intervals until it has a block again); nothing is stored in the
database. Windows reach a history in the order the process serves them: one shovel's
requests are expected one after the other, as a shovel records its cycles.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable, Sequence
from typing import Any

from hpinn.case_history import CaseHistory
from hpinn.uncertainty import Calibration

__all__ = ["MAX_SHOVEL_HISTORIES", "SHOVEL_CASES", "ShovelCases", "shovel_histories", "version_key"]

MAX_SHOVEL_HISTORIES = 256
"""Histories one process keeps (least recently used dropped): a mine's shovels times the
versions that serve them, with room to spare, at ~50 kB each (~13 MB in all)."""


class ShovelCases:
    """A bounded, least-recently-used map (model version, shovel_id) -> `CaseHistory`.

    Thread-safe for its own map; a history itself is updated under the model's lock (the
    interval pass runs under it, ``app.predictions.service``).

    Raises:
        ValueError: ``max_histories`` < 1.
    """

    def __init__(self, max_histories: int = MAX_SHOVEL_HISTORIES) -> None:
        if max_histories < 1:
            raise ValueError(f"max_histories must be >= 1, got {max_histories}")
        self.max_histories = max_histories
        self._lock = threading.Lock()
        self._items: OrderedDict[tuple[Hashable, str], tuple[Calibration, CaseHistory]] = (
            OrderedDict()
        )

    def __len__(self) -> int:
        return len(self._items)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def get(self, version: Hashable, shovel_id: str, calibration: Calibration) -> CaseHistory:
        """The history of ``shovel_id`` under ``version`` (made empty on first use, or when
        the version's calibration is not the one it was made for; the most recently used
        afterwards)."""
        key = (version, shovel_id)
        with self._lock:
            entry = self._items.get(key)
            if entry is None or (entry[0] is not calibration and entry[0] != calibration):
                entry = (calibration, CaseHistory.for_calibration(calibration))
                self._items[key] = entry
                while len(self._items) > self.max_histories:
                    self._items.popitem(last=False)
            else:
                self._items.move_to_end(key)
            return entry[1]

    def histories(
        self,
        version: Hashable,
        calibration: Calibration | None,
        shovel_ids: Sequence[str | None],
        measured: Sequence[Any | None],
    ) -> list[CaseHistory | None] | None:
        """Per window, the history of its shovel where the window has a ``shovel_id`` and
        measured forces and ``calibration`` has case types; None when no window has one
        (the per-window intervals, nothing kept)."""
        data = None if calibration is None else calibration.dataset
        if calibration is None or data is None or not data.gates:
            return None
        out: list[CaseHistory | None] = [
            None if sid is None or m is None else self.get(version, sid, calibration)
            for sid, m in zip(shovel_ids, measured, strict=True)
        ]
        return out if any(h is not None for h in out) else None


SHOVEL_CASES = ShovelCases()
"""This process's histories (module docstring)."""


def version_key(version: Any) -> tuple[str, str, str, int | None]:
    """The key of a served version: its model name, version, weights sha256 and row id."""
    return (str(version.model.name), str(version.version), str(version.sha256),
            getattr(version, "id", None))  # fmt: skip


def shovel_histories(
    version: Any, loaded: Any, prepared: Sequence[Any], measured: Sequence[Any | None]
) -> list[CaseHistory | None] | None:
    """Per prepared window of a request (``PreparedWindow``), the history of its shovel in
    `SHOVEL_CASES` (see `ShovelCases.histories`), or None."""
    return SHOVEL_CASES.histories(
        version_key(version),
        loaded.predictor.calibration,
        [p.window.shovel_id for p in prepared],
        measured,
    )
