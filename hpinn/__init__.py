"""hpinn: hybrid physics-informed deep neural network for electric-cable-shovel loads.

The library knows nothing of the web service (``app/``), which imports it.
Sub-packages: ``physics`` (pure torch functions), ``simulate`` (synthetic dig cycles),
``data`` (dataset files), ``models`` (HPINN, DeLaN and baselines), ``train``, ``evaluate``.
"""

__version__ = "0.1.0"
