"""The error raised for every problem with a dataset file or table.

::

    ValueError
    └── DatasetError      bad file, column, row or metadata (message names each, and the fix)
"""

from __future__ import annotations

__all__ = ["DatasetError"]


class DatasetError(ValueError):
    """A dataset file or in-memory table is unusable.

    The message always names the source (file path, or ``<memory>`` for a table built in
    memory), and where they apply the column, the row and the fix, e.g.
    ``data.csv: column 'psi', row 17 (line 19): value is NaN; every value must be finite``.
    """
