"""Layer 3: algorithms produce nominal actions; SafetyWrapper applies the filter."""

from parallelcbf_core.algorithms.base import Algorithm, load
from parallelcbf_core.algorithms.bc import BCConfig, BehaviorCloning
from parallelcbf_core.algorithms.critic import CriticConfig, CriticResult, warmup_critic
from parallelcbf_core.algorithms.dagger import DAgger, DAggerConfig
from parallelcbf_core.algorithms.nominal import (
    goal_seeking_pd,
    random_actions,
    toward_nearest_obstacle,
    toward_nearest_wall,
)
from parallelcbf_core.algorithms.policies import (
    BACKBONES,
    PolicyAlgorithm,
    PolicyConfig,
    PolicyNetwork,
    PolicyState,
    SequenceOutput,
    concat_states,
    gaussian,
    select_state,
)
from parallelcbf_core.algorithms.ppo import KLAnchoredPPO, PPOConfig
from parallelcbf_core.algorithms.teacher import ScriptedTeacher, TeacherConfig

__all__ = [
    "BACKBONES",
    "Algorithm",
    "BCConfig",
    "BehaviorCloning",
    "CriticConfig",
    "CriticResult",
    "DAgger",
    "DAggerConfig",
    "KLAnchoredPPO",
    "PPOConfig",
    "PolicyAlgorithm",
    "PolicyConfig",
    "PolicyNetwork",
    "PolicyState",
    "ScriptedTeacher",
    "SequenceOutput",
    "TeacherConfig",
    "concat_states",
    "gaussian",
    "goal_seeking_pd",
    "load",
    "random_actions",
    "select_state",
    "toward_nearest_obstacle",
    "toward_nearest_wall",
    "warmup_critic",
]
