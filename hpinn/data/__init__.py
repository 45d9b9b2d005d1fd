"""Dataset files of dig cycles: format, validation, loading, writing, splitting and batching.

The format is conventions §4: a long-form table (one row per sample, columns in
`hpinn.data.columns`) in Parquet or CSV, with the configuration metadata (`DatasetMeta`)
under the key ``hpinn``. `load_dataset` and `Dataset.from_frame` validate every table and
raise `DatasetError` naming the file, the column, the row and the fix.

Modules: ``columns`` (names, units), ``meta`` (`DatasetMeta`, `Split`), ``validate`` (the
gate every table passes), ``dataset`` (`Dataset`, `Cycle`), ``split`` (`make_split`,
`run_split`), ``batching`` (`padded_batch`, `complete_derivatives`: shared with
`hpinn.inference`), ``io`` (files).

Public API::

    load_dataset(path) -> Dataset           write_dataset(data, path, meta=None) -> Path
    Dataset.from_frame(table, meta)         Dataset.to_batch(cycle_ids=None, dtype=...)
    Dataset.train_test(...) -> TrainTest    make_split(cycle_ids, test_fraction, seed)
    run_split(cycle_ids, recorded, ...)     complete_derivatives(arrays, dts)
    padded_batch(columns, starts, lengths, dts, dtype=...) -> SequenceBatch
    DatasetMeta, Split, Cycle, DatasetError
"""

from hpinn.data import columns
from hpinn.data._errors import DatasetError
from hpinn.data.batching import complete_derivatives, padded_batch
from hpinn.data.dataset import Cycle, Dataset, TrainTest
from hpinn.data.io import load_dataset, sidecar_path, write_dataset
from hpinn.data.meta import FORMAT_VERSION, META_KEY, DatasetMeta, Split
from hpinn.data.split import RunSplit, make_split, run_split
from hpinn.data.validate import DT_RTOL, validate_table

__all__ = [
    "DT_RTOL",
    "FORMAT_VERSION",
    "META_KEY",
    "Cycle",
    "Dataset",
    "DatasetError",
    "DatasetMeta",
    "RunSplit",
    "Split",
    "TrainTest",
    "columns",
    "complete_derivatives",
    "load_dataset",
    "make_split",
    "padded_batch",
    "run_split",
    "sidecar_path",
    "validate_table",
    "write_dataset",
]
