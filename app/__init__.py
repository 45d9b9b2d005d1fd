"""The HPINN prediction service (FastAPI). Imports hpinn; hpinn never imports app."""
