"""Layer 3: algorithms produce nominal actions; SafetyWrapper applies the filter."""

from parallelcbf_core.algorithms.nominal import (
    goal_seeking_pd,
    random_actions,
    toward_nearest_obstacle,
    toward_nearest_wall,
)

__all__ = ["goal_seeking_pd", "random_actions", "toward_nearest_obstacle", "toward_nearest_wall"]
