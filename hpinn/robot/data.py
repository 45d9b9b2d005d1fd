"""Robot datasets: ``trajectory_id, q_<i>, qd_<i>, qdd_<i>, tau_<i>`` (Parquet or CSV)."""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

__all__ = ["PREFIXES", "RobotDataError", "RobotDataset", "is_robot_table", "load_robot_dataset"]

PREFIXES = ("q", "qd", "qdd", "tau")
"""Column prefixes: position, velocity, acceleration, generalized force of joint ``i``."""

_COLUMN = re.compile(r"^(q|qd|qdd|tau)_(\d+)$")

FloatArray = npt.NDArray[np.float64]


class RobotDataError(ValueError):
    """A robot dataset is unusable; the message names the file, the column and the row."""


@dataclass(frozen=True)
class RobotDataset:
    """Samples of an n-joint robot, in file order.

    Attributes:
        q, qd, qdd, tau: ``(N, n)`` float64 arrays (joint order = column index order).
        trajectory: ``(N,)`` the trajectory id of each sample (str).
        joints: the column indices of the joints, e.g. ``(0, 1)`` or ``(1, 2)``.
        source: the file (or ``"<columns>"``), for messages.
        fingerprint: sha256 of the numeric content and the trajectory ids.
    """

    q: FloatArray
    qd: FloatArray
    qdd: FloatArray
    tau: FloatArray
    trajectory: npt.NDArray[np.str_]
    joints: tuple[int, ...]
    source: str
    fingerprint: str

    @property
    def n_dof(self) -> int:
        return len(self.joints)

    @property
    def n_samples(self) -> int:
        return int(self.q.shape[0])

    @property
    def trajectory_ids(self) -> tuple[str, ...]:
        """Distinct trajectory ids in order of first appearance."""
        _, first = np.unique(self.trajectory, return_index=True)
        return tuple(str(self.trajectory[i]) for i in sorted(first))

    def subset(self, trajectory_ids: Sequence[str]) -> RobotDataset:
        """The samples of the given trajectories (file order kept)."""
        keep = np.isin(self.trajectory, np.asarray(list(trajectory_ids), dtype=str))
        return RobotDataset(
            q=self.q[keep], qd=self.qd[keep], qdd=self.qdd[keep], tau=self.tau[keep],
            trajectory=self.trajectory[keep], joints=self.joints, source=self.source,
            fingerprint=self.fingerprint,
        )  # fmt: skip

    @classmethod
    def from_columns(
        cls, columns: Mapping[str, Any] | pa.Table, *, source: str = "<columns>"
    ) -> RobotDataset:
        """Validate a table (mapping of column name -> values, or a pyarrow Table)."""
        table = columns if isinstance(columns, pa.Table) else pa.table(dict(columns))
        names = table.column_names
        if "trajectory_id" not in names:
            raise RobotDataError(
                f"{source}: no 'trajectory_id' column; a robot dataset has the columns "
                "trajectory_id, q_<i>, qd_<i>, qdd_<i>, tau_<i>"
            )
        found: dict[str, set[int]] = {p: set() for p in PREFIXES}
        for name in names:
            m = _COLUMN.match(name)
            if m:
                found[m.group(1)].add(int(m.group(2)))
        joints = sorted(found["q"])
        if not joints:
            raise RobotDataError(
                f"{source}: no joint columns q_<i>; give q_<i>, qd_<i>, qdd_<i>, tau_<i> for "
                "each joint i (0, 1, ... or 1, 2, ...)"
            )
        if joints != list(range(joints[0], joints[0] + len(joints))) or joints[0] not in (0, 1):
            raise RobotDataError(
                f"{source}: joint indices {joints} of the q_<i> columns must be consecutive "
                "from 0 or 1"
            )
        for prefix in PREFIXES[1:]:
            missing = sorted(set(joints) - found[prefix])
            extra = sorted(found[prefix] - set(joints))
            if missing or extra:
                bad = f"{prefix}_{(missing or extra)[0]}"
                raise RobotDataError(
                    f"{source}: column '{bad}' is {'missing' if missing else 'unexpected'}; "
                    f"every joint of q_<i> ({joints}) needs qd_<i>, qdd_<i> and tau_<i>"
                )
        ids_col = table.column("trajectory_id")
        if ids_col.null_count:
            row = int(np.flatnonzero(np.asarray(ids_col.is_null()))[0])
            raise RobotDataError(f"{source}: column 'trajectory_id', row {row}: empty value")
        trajectory = np.asarray([str(v) for v in ids_col.to_pylist()], dtype=str)
        if trajectory.size == 0:
            raise RobotDataError(f"{source}: the table has no rows")
        arrays: dict[str, FloatArray] = {}
        for prefix in PREFIXES:
            cols = []
            for j in joints:
                name = f"{prefix}_{j}"
                col = table.column(name)
                try:
                    values = np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64)
                except (ValueError, TypeError, pa.ArrowInvalid) as exc:
                    raise RobotDataError(
                        f"{source}: column '{name}' is not numeric ({exc})"
                    ) from exc
                bad_rows = np.flatnonzero(~np.isfinite(values))
                if bad_rows.size:
                    raise RobotDataError(
                        f"{source}: column '{name}', row {int(bad_rows[0])}: "
                        f"{values[bad_rows[0]]} is not a finite number"
                    )
                cols.append(values)
            arrays[prefix] = np.stack(cols, axis=-1)
        digest = hashlib.sha256()
        for prefix in PREFIXES:
            digest.update(np.ascontiguousarray(arrays[prefix]).tobytes())
        digest.update("\0".join(trajectory.tolist()).encode())
        return cls(
            q=arrays["q"], qd=arrays["qd"], qdd=arrays["qdd"], tau=arrays["tau"],
            trajectory=trajectory, joints=tuple(joints), source=source,
            fingerprint=digest.hexdigest(),
        )  # fmt: skip

    def to_table(self) -> pa.Table:
        """The long-form table (columns as the file format)."""
        cols: dict[str, Any] = {"trajectory_id": self.trajectory.tolist()}
        for prefix, arr in zip(PREFIXES, (self.q, self.qd, self.qdd, self.tau), strict=True):
            for k, j in enumerate(self.joints):
                cols[f"{prefix}_{j}"] = arr[:, k]
        return pa.table(cols)

    def write(self, path: str | os.PathLike[str]) -> Path:
        """Write as Parquet (``.parquet``/``.pq``) or CSV (``.csv``)."""
        p = Path(path)
        if p.suffix in (".parquet", ".pq"):
            pq.write_table(self.to_table(), p)
        elif p.suffix == ".csv":
            pacsv.write_csv(self.to_table(), p)
        else:
            raise RobotDataError(f"{p}: write .parquet or .csv")
        return p


def _read_table(path: Path) -> pa.Table:
    if path.suffix in (".parquet", ".pq"):
        return pq.read_table(path)
    if path.suffix == ".csv":
        opts = pacsv.ConvertOptions(column_types={"trajectory_id": pa.string()})
        return pacsv.read_csv(path, convert_options=opts)
    raise RobotDataError(f"{path}: unknown file type {path.suffix!r}; give .parquet or .csv")


def is_robot_table(path: str | os.PathLike[str]) -> bool:
    """Whether the file's columns look like a robot dataset (``trajectory_id`` and ``q_<i>``)."""
    p = Path(path)
    if p.suffix in (".parquet", ".pq"):
        names = pq.read_schema(p).names
    elif p.suffix == ".csv":
        with p.open(encoding="utf-8") as fh:
            names = [n.strip().strip('"') for n in fh.readline().split(",")]
    else:
        return False
    return "trajectory_id" in names and any(_COLUMN.match(n) for n in names)


def load_robot_dataset(path: str | os.PathLike[str]) -> RobotDataset:
    """Load and validate a robot dataset file (see the module docstring).

    Raises:
        RobotDataError: naming the file, the column and the row.
    """
    p = Path(path)
    if not p.is_file():
        raise RobotDataError(f"{p}: no such file")
    try:
        table = _read_table(p)
    except (pa.ArrowInvalid, OSError) as exc:
        raise RobotDataError(f"{p}: cannot read the table: {exc}") from exc
    return RobotDataset.from_columns(table, source=str(p))
