"""Model registry: named models, immutable versions (verified checkpoints), movable aliases."""
