"""Predictions: single windows and batches, stored runs, listings and the ops summary."""
