"""Dataset files of dig cycles: format, validation, loading, writing and batching.

The format is conventions §4: a long-form table (one row per sample, columns in
`hpinn.data.columns`) in Parquet or CSV, with the configuration metadata (`DatasetMeta`)
under the key ``hpinn``. `load_dataset` and `Dataset.from_frame` validate every table and
raise `DatasetError` naming the file, the column, the row and the fix.

Public API::

    load_dataset(path) -> Dataset           write_dataset(data, path, meta=None) -> Path
    Dataset.from_frame(table, meta)         Dataset.to_batch(cycle_ids=None, dtype=...)
    Dataset.train_test(...) -> TrainTest    make_split(cycle_ids, test_fraction, seed)
    DatasetMeta, Split, Cycle, DatasetError
"""

from hpinn.data import columns
from hpinn.data._errors import DatasetError
from hpinn.data.dataset import DT_RTOL, Cycle, Dataset, TrainTest, make_split
from hpinn.data.io import load_dataset, sidecar_path, write_dataset
from hpinn.data.meta import FORMAT_VERSION, META_KEY, DatasetMeta, Split

__all__ = [
    "DT_RTOL",
    "FORMAT_VERSION",
    "META_KEY",
    "Cycle",
    "Dataset",
    "DatasetError",
    "DatasetMeta",
    "Split",
    "TrainTest",
    "columns",
    "load_dataset",
    "make_split",
    "sidecar_path",
    "write_dataset",
]
