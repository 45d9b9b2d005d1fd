"""The paper's synthetic study end to end (`hpinn reproduce`): data, training, tables, plots.

Steps (every number is measured on the recorded test split of each dataset):

1. **Noise study** (paper Tables 1–3, Figs. 9–11): simulate the dataset at each noise level
   (WK-55, 1000 cycles, 800/200 split by default), train the HPINN on each, evaluate hoist,
   crowd and the latent F_n against the noisy targets (as the paper) and the clean truth.
2. **Method comparison** (Table 5 style) on the ``comparison_noise`` set (10 %): the
   analytical baseline, the pure LSTM and the HPINN on the same test cycles; RMSE ratios.
3. **Sample efficiency**: LSTM and HPINN trained on 25 … 800 cycles of the comparison set
   (seeded subsets; the validation cycles are carved from them), test R².
4. **Plots** (PNG, matplotlib Agg): predicted vs true hoist / crowd / F_n over one test cycle
   at each noise level, F_n predicted vs truth scatter, the sample-efficiency curve.

Outputs under ``out``: ``data/`` (the datasets), ``runs/<kind>-<tag>/`` (``hpinn.train``
run directories with their checkpoints), ``study.json`` (every figure), ``README.md`` (the
tables, beside the paper's numbers), ``*.png``. The study is restartable: a dataset file or
a finished run (checkpoint with test metrics) already in ``out`` is reused, not redone.
`StudyConfig.noise_options` (`NoiseOptions`) gives the HPINN its own options at chosen noise
levels (``hpinn reproduce --noise-options``). Nothing here looks at the simulator's hidden
law; the test cycles are never used for training or model selection.

Modules: `hpinn.study.config` (`StudyConfig`, `StudyResult`), `hpinn.study.runner` (the
dataset cache, the runs, `run_study`), `hpinn.study.tables` (the Markdown tables beside the
paper's numbers), `hpinn.study.plots` (the PNGs; matplotlib, the optional extra ``plot``).
The study is the top layer of the library: it uses simulate, data, train, evaluate and
models; nothing in the library imports it.
"""

from hpinn.study.config import NoiseOptions, StudyConfig, StudyResult
from hpinn.study.runner import run_study
from hpinn.study.tables import PAPER_TABLE5, PAPER_TABLES

__all__ = [
    "PAPER_TABLE5",
    "PAPER_TABLES",
    "NoiseOptions",
    "StudyConfig",
    "StudyResult",
    "run_study",
]
