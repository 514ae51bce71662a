"""Layer 3: algorithms produce nominal actions; SafetyWrapper applies the filter."""

from parallelcbf_core.algorithms.base import Algorithm, load
from parallelcbf_core.algorithms.nominal import (
    goal_seeking_pd,
    random_actions,
    toward_nearest_obstacle,
    toward_nearest_wall,
)
from parallelcbf_core.algorithms.teacher import ScriptedTeacher, TeacherConfig

__all__ = [
    "Algorithm",
    "ScriptedTeacher",
    "TeacherConfig",
    "goal_seeking_pd",
    "load",
    "random_actions",
    "toward_nearest_obstacle",
    "toward_nearest_wall",
]
