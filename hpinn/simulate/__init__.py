"""Sub-package; see docs/architecture.md."""
