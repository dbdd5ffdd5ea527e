"""TensorDict keys shared by the environments, networks, hindsight replay and loss.

One place for the names, so that a research user who writes their own loss or buffer reads
the same keys the built-in ones do.
"""

from __future__ import annotations

from tensordict.utils import NestedKey

OBSERVATION: NestedKey = "observation"
ACHIEVED_GOAL: NestedKey = "achieved_goal"
DESIRED_GOAL: NestedKey = "desired_goal"
GOAL_FEATURES: NestedKey = "goal_features"

ACTION: NestedKey = "action"
ACTION_TYPE: NestedKey = ("action", "action_type")
ACTION_PARAMS: NestedKey = ("action", "action_params")
ACTION_VALUE: NestedKey = "action_value"

REWARD: NestedKey = "reward"
DONE: NestedKey = "done"
TERMINATED: NestedKey = "terminated"
TRUNCATED: NestedKey = "truncated"
SUCCESS: NestedKey = "success"

STATE_POSITION: NestedKey = ("state", "position")
STATE_SPEED: NestedKey = ("state", "speed")
STATE_HEADING: NestedKey = ("state", "heading")
STATE_TARGET: NestedKey = ("state", "target")
STATE_SUPPLY: NestedKey = ("state", "supply")
STATE_CARRYING: NestedKey = ("state", "carrying")

# The discrete actions of the paper (§3.3): k1 MOVE, k2 TURN, k3 CATCH (relay only).
MOVE: int = 0
TURN: int = 1
CATCH: int = 2
