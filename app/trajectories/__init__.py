"""Trajectory planner endpoints: score and optimise dig trajectories against a scanned pile."""
