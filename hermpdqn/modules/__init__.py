"""Networks and policy of the P-DQN family (paper §4.1, Figure 4): goal features,
actor-parameter network, multi-pass / single-pass Q-networks, greedy selection, exploration."""

from __future__ import annotations

from hermpdqn.modules.goal_features import GoalFeatures, goal_features, goal_features_dim
from hermpdqn.modules.networks import (
    HIDDEN_PRESETS,
    ActorParamNet,
    FunctionalMLP,
    InvertGradients,
    resolve_hidden_sizes,
)
from hermpdqn.modules.policy import (
    FusedPDQNPolicy,
    GreedyAction,
    PDQNAgent,
    PDQNExploration,
    make_actor,
    make_agent,
    make_policy,
    make_qnet,
)
from hermpdqn.modules.qnets import MultiPassQNet, SinglePassQNet

__all__ = [
    "HIDDEN_PRESETS",
    "ActorParamNet",
    "FunctionalMLP",
    "FusedPDQNPolicy",
    "GoalFeatures",
    "GreedyAction",
    "InvertGradients",
    "MultiPassQNet",
    "PDQNAgent",
    "PDQNExploration",
    "SinglePassQNet",
    "goal_features",
    "goal_features_dim",
    "make_actor",
    "make_agent",
    "make_policy",
    "make_qnet",
    "resolve_hidden_sizes",
]
