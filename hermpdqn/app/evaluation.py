"""Greedy evaluation on fixed seeds: the paper's protocol (1000 episodes, success rate eq. 18).

Episodes run side by side in one batched environment seeded with a fixed evaluation seed, so
every policy is scored on the same sequence of start states whatever the training seed. Each
environment contributes its first episodes only up to the requested count; the rollout of a
round stops once every environment has finished its episode.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from hermpdqn import keys
from hermpdqn.plotting import Episode, episode_from_rollout

EVAL_KEYS = (
    "success_rate",
    "failure_rate",
    "collision_rate",
    "timeout_rate",
    "mean_reward",
    "mean_length",
    "episodes",
)
STAGED_EVAL_KEYS = ("mean_pairs_delivered",)
"""Added to the result for tasks with several supply-target pairs."""
STAGE_BREAKDOWN_KEY = "failures_by_stage"
"""Added to the result for tasks with stages (the relay tasks): ``{stage: share of all
episodes}`` of the episodes that failed (a failed terminal or the horizon) in that stage. The
relay task's stages are 0 (before the catch) and 1 (carrying); the multi-stage task's are
2·pair + carrying."""


@torch.no_grad()
def evaluation_rollouts(
    policy: Callable[[TensorDictBase], TensorDictBase],
    make_env: Callable[[int], EnvBase],
    *,
    episodes: int,
    seed: int,
    num_envs: int = 100,
) -> Iterator[TensorDictBase]:
    """The rounds of the evaluation protocol: greedy rollouts [N, T] of one batched environment
    seeded with ``seed``, until every environment has finished one episode, as many rounds as
    ``episodes`` needs (each environment's first episode of a round counts; see
    :func:`first_episode_steps`). :func:`evaluate_policy` scores them; analyses that need more
    than its summary replay exactly the same episodes."""
    if episodes <= 0:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    num_envs = min(num_envs, episodes)
    env = make_env(num_envs)
    env.set_seed(seed)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(math.ceil(episodes / num_envs)):
            yield env.rollout(
                max_steps=env.max_steps,
                policy=policy,
                break_when_any_done=False,
                break_when_all_done=True,
                auto_reset=True,
            )


def first_episode_steps(done: torch.Tensor) -> torch.Tensor:
    """[N, T] mask of the steps at or before each environment's first done (its first episode)."""
    return done.long().cumsum(-1) - done.long() == 0


def evaluate_policy(
    policy: Callable[[TensorDictBase], TensorDictBase],
    make_env: Callable[[int], EnvBase],
    *,
    episodes: int,
    seed: int,
    num_envs: int = 100,
    return_trajectories: int = 0,
    on_round: Callable[[int], None] | None = None,
    stage_key: NestedKey | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` greedy episodes; return success rate, mean reward and mean length.

    Args:
        policy: a module writing ``("action", "action_type")`` and ``("action", "action_params")``;
            run under ``ExplorationType.DETERMINISTIC`` (no ε, no noise).
        make_env: builds the evaluation env for a given ``num_envs``.
        episodes: number of episodes (the paper: 1000).
        seed: seed of the evaluation environments.
        num_envs: episodes run side by side.
        return_trajectories: also return the UAV (and supply) positions of the first few episodes,
            for plots of trajectories (paper Fig. 7).
        on_round: called after each round of episodes run side by side with the number of
            episodes scored so far (a progress display).
        stage_key: the state entry that holds each step's stage, for ``STAGE_BREAKDOWN_KEY``;
            default: the env's own ``stage_key`` (the relay tasks'), none for an env without
            one.

    Returns:
        ``{"success_rate", "failure_rate", "collision_rate", "timeout_rate", "mean_reward",
        "mean_length", "episodes"}``, for staged tasks ``STAGED_EVAL_KEYS`` and
        ``STAGE_BREAKDOWN_KEY``, and, if asked,
        ``"trajectories"``: the first episodes as :class:`hermpdqn.plotting.Episode`.
    """
    # Running counts and sums, not per-episode lists: memory stays that of one round of
    # ``num_envs`` episodes however many episodes are scored. Rewards, lengths and the counts
    # are whole numbers, so their float64 sums are exact and the means equal those of the
    # per-episode values.
    totals = dict.fromkeys(
        ("success", "failure", "collision", "timeout", "reward", "length", "pairs"), 0.0
    )
    staged = False
    failed_in_stage: dict[int, float] | None = None  # a dict once the rollouts show stages
    scored = 0
    trajectories: list[Episode] = []
    built: list[EnvBase] = []  # the env the rounds run in, for its stage key

    def build(n: int) -> EnvBase:
        built.append(make_env(n))
        return built[-1]

    for rollout in evaluation_rollouts(
        policy, build, episodes=episodes, seed=seed, num_envs=num_envs
    ):
        take = min(rollout.shape[0], episodes - scored)  # the last round may run more envs
        done = rollout["next", keys.DONE].squeeze(-1)[:take]  # [N, T]
        before = first_episode_steps(done)
        reward = rollout["next", keys.REWARD].squeeze(-1)[:take]
        success = rollout["next", keys.SUCCESS].squeeze(-1)[:take]
        won = (success & before).any(-1)
        # How the other episodes ended, at their first done step: a terminal state that is
        # not the goal (leaving the arena) or the horizon.
        first_done = done & before
        terminated = rollout["next", keys.TERMINATED].squeeze(-1)[:take]
        totals["success"] += float(won.double().sum())
        totals["failure"] += float(((first_done & terminated).any(-1) & ~won).double().sum())
        totals["timeout"] += float(((first_done & ~terminated).any(-1) & ~won).double().sum())
        nxt_state = rollout["next", "state"]
        if stage_key is None and built:
            stage_key = getattr(built[0], "stage_key", None)
        if stage_key is not None:
            # the stage of each failed episode at its last step (the step itself, its t)
            failed_in_stage = {} if failed_in_stage is None else failed_in_stage
            at = rollout.get(stage_key).squeeze(-1)[:take].long()
            last = (at * first_done).sum(-1)[~won]
            for stage, count in zip(*torch.unique(last, return_counts=True), strict=True):
                failed_in_stage[int(stage)] = failed_in_stage.get(int(stage), 0.0) + float(count)
        if "collided" in nxt_state:
            collided = nxt_state["collided"].squeeze(-1)[:take]
            totals["collision"] += float((first_done & collided).any(-1).double().sum())
        if "stage" in nxt_state:
            # the stage at each episode's last step: stage // 2 pairs were delivered before it,
            # and a success adds the last pair (whose delivery leaves the stage at 2K - 1)
            staged = True
            stage = nxt_state["stage"].squeeze(-1)[:take]
            last = (stage * first_done).sum(-1)
            totals["pairs"] += float((last // 2 + won.long()).double().sum())
        totals["reward"] += float((reward * before).double().sum())
        totals["length"] += float(before.double().sum())
        scored += take
        if len(trajectories) < return_trajectories:
            trajectories.extend(_trajectories(rollout, return_trajectories - len(trajectories)))
        if on_round is not None:
            on_round(scored)
    result: dict[str, Any] = {
        "success_rate": totals["success"] / scored,
        "failure_rate": totals["failure"] / scored,
        "collision_rate": totals["collision"] / scored,
        "timeout_rate": totals["timeout"] / scored,
        "mean_reward": totals["reward"] / scored,
        "mean_length": totals["length"] / scored,
        "episodes": int(episodes),
    }
    if staged:
        result["mean_pairs_delivered"] = totals["pairs"] / scored
    if failed_in_stage is not None:
        result[STAGE_BREAKDOWN_KEY] = {
            str(k): failed_in_stage[k] / scored for k in sorted(failed_in_stage)
        }
    if return_trajectories:
        result["trajectories"] = trajectories
    return result


def describe_evaluation(result: dict[str, Any]) -> str:
    """One line of an evaluation's outcome, for the CLIs (``train`` and ``evaluate``)."""
    ends = f"failed terminal {result['failure_rate']:.3f}"
    if result.get("collision_rate"):
        ends += f", of which no-fly zones {result['collision_rate']:.3f}"
    ends += f", timeout {result['timeout_rate']:.3f}"
    if "mean_pairs_delivered" in result:
        ends += f", pairs delivered {result['mean_pairs_delivered']:.2f}"
    if result.get(STAGE_BREAKDOWN_KEY):
        shares = ", ".join(f"stage {k} {v:.3f}" for k, v in result[STAGE_BREAKDOWN_KEY].items())
        ends += f"; failed by stage: {shares}"
    return (
        f"success rate {result['success_rate']:.3f} ({ends}), mean reward "
        f"{result['mean_reward']:.2f}, mean length {result['mean_length']:.1f}"
    )


def _trajectories(rollout: TensorDictBase, n: int) -> list[Episode]:
    return [
        episode_from_rollout(rollout, env_index=i, episode=0)
        for i in range(min(n, rollout.shape[0]))
    ]
