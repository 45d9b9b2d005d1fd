"""Datasets domain: upload, validate (hpinn.data), store and list training datasets."""
