"""Networks and policy of the P-DQN family (paper §4.1, Figure 4): goal features,
actor-parameter network, multi-pass / single-pass Q-networks, greedy selection, exploration."""

from __future__ import annotations

from hermpdqn.modules.goal_features import (
    GoalFeatures,
    feature_fn,
    goal_features,
    goal_features_dim,
    zone_path_features,
)
from hermpdqn.modules.networks import (
    HIDDEN_PRESETS,
    ActorParamNet,
    FunctionalMLP,
    InvertGradients,
    resolve_hidden_sizes,
)
from hermpdqn.modules.policy import (
    QNET_KINDS,
    PDQNAgent,
    PDQNExploration,
    PDQNPolicy,
    make_actor,
    make_agent,
    make_qnet,
)
from hermpdqn.modules.qnets import MultiPassQNet, SinglePassQNet

__all__ = [
    "HIDDEN_PRESETS",
    "QNET_KINDS",
    "ActorParamNet",
    "FunctionalMLP",
    "GoalFeatures",
    "InvertGradients",
    "MultiPassQNet",
    "PDQNAgent",
    "PDQNExploration",
    "PDQNPolicy",
    "SinglePassQNet",
    "feature_fn",
    "goal_features",
    "goal_features_dim",
    "make_actor",
    "make_agent",
    "make_qnet",
    "resolve_hidden_sizes",
    "zone_path_features",
]
