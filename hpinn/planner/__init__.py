"""Trajectory planning against a scanned ore pile: surfaces, scoring, ranking, optimisation.

* ``surface``: pile profiles and heightmaps in the digging plane, dig depth (conventions §1);
* ``candidates``: a candidate trajectory (joint or tip space) and its checks (``arrays``: the
  one finite 1-D array check, shared with the surfaces);
* ``scoring``: depth, loads (one batched model call), energy, payload, drive-limit violations
  and the ranking of candidate trajectories;
* ``family``: the optimiser's trajectory family, smooth sixth-order polynomial tip paths (the
  paper's Eq. 16) with seven bounded parameters, and random members of it;
* ``optimize``: gradient descent through the differentiable model over the family with
  penalties, from several starts.

See docs/planner.md.
"""

from hpinn.planner.scoring import (
    OBJECTIVES,
    SERIES,
    VIOLATION_KINDS,
    Candidate,
    CandidateError,
    CandidateScore,
    Objective,
    PredictFn,
    ScoreResult,
    Violation,
    objective_value,
    rank,
    score_candidates,
)
from hpinn.planner.surface import (
    HeightmapSurface,
    ProfileSurface,
    Surface,
    SurfaceError,
    dig_depth,
)

__all__ = [
    "OBJECTIVES",
    "SERIES",
    "VIOLATION_KINDS",
    "Candidate",
    "CandidateError",
    "CandidateScore",
    "HeightmapSurface",
    "Objective",
    "PredictFn",
    "ProfileSurface",
    "ScoreResult",
    "Surface",
    "SurfaceError",
    "Violation",
    "dig_depth",
    "objective_value",
    "rank",
    "score_candidates",
]
