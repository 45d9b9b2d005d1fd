"""Artifacts by URL: model versions, datasets and training state outside the data directory."""
