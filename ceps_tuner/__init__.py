"""ceps_tuner package: cross-entropy policy search (CEM, GCEPS, LCEPS); the cores import without ROS."""

from .cem import (CEM, CEMRecord, CEMResult, CEMSettings, Distribution, blend, cem_update, n_elites,
                  sample, weighted_update)
from .search import (GCEPS, LCEPS, ActiveTargetSelector, IterationRecord, SearchResult,
                     SearchSettings, SweepSelector, expected_improvement)

__all__ = ["CEM", "CEMRecord", "CEMResult", "CEMSettings", "Distribution", "blend", "cem_update",
           "n_elites", "sample", "weighted_update", "GCEPS", "LCEPS", "ActiveTargetSelector",
           "IterationRecord", "SearchResult", "SearchSettings", "SweepSelector",
           "expected_improvement"]
