"""The hindsight relabelling rule (paper §4.2-4.3, Algorithm 1), in one place.

Everything that decides *which* goal a sampled transition is trained on, *what reward* it gets
and *whether it is terminal* lives in :class:`HindsightRelabeller`. The replay buffer
(:mod:`hermpdqn.data.buffer`) only keeps the episode bookkeeping and calls it at sample time.

Relabelling at sample time instead of storing copies (Algorithm 1 stores k copies per step)
gives the same distribution (a fraction ``k / (1 + k)`` of the sampled transitions carry a
hindsight goal, 0.8 for k = 4) while keeping the buffer at one slot per real transition.

The rule
--------
A relabel goal for the transition at step ``t`` is the **next** achieved goal
``("next", "achieved_goal")`` of a step ``j`` of the *same* episode (of the same env) with
``j`` in the candidate window of ``t``: the goal the agent actually reached *after* acting.
(The achieved goal *before* the action at ``t`` is not reachable by that action; using it is
one of the defects of torchrl's ``HERReplayBuffer``.)

- ``future``: ``j`` uniform in ``[t, end]`` (includes ``t`` itself and the last step, which
  the original code never used);
- ``final``: ``j = end``;
- ``episode``: ``j`` uniform in ``[start, end]``;
- ``none``: nothing is rewritten (the MP-DQN / P-DQN baselines).

``[start, end]`` is the whole episode, or with goal switching the stage segment of ``t`` (below).

For every transition of a hindsight strategy (relabelled or not) the networks' goal inputs are
rewritten consistently: ``"desired_goal"`` and ``("next", "desired_goal")`` both become the
relabel goal (the observation holds no goal features, so nothing stale is left); the reward is
recomputed with the environment's ``compute_reward(next achieved goal, goal)`` (eqs. 6-7);
``("next", "terminated")`` is ``out-of-bounds termination OR (goal reached AND
successes_terminate)``: success termination depends on the goal, out-of-bounds termination does
not. ``terminal_on_relabelled_success=False`` reproduces the original code instead: every
transition keeps the environment's terminal flag (a relabelled success is not terminal).

Goal switching (GSM, relay tasks)
---------------------------------
The stage of a transition is the integer read at ``stage_key`` at ``t`` (the relay task's
``("state", "carrying")``, 0 or 1; the multi-stage relay task's ``("state", "stage")``,
``2·pair + carrying``). Even stages fetch a supply, odd stages carry one to its target; a relay
task with K pairs has 2K stages and the relay task is K = 1. The environment writes the goals by
stage: while fetching, achieved = UAV position and desired = the supply; while carrying,
achieved = the supply (= UAV position) and desired = its target. A *stage change* is a
transition whose stage at ``t + 1`` differs from the one at ``t``: the catch (even to odd) and,
with several pairs, a delivery that is not the last (odd to the next even stage). Its
``"desired_goal"`` is the stage's goal and its ``("next", "desired_goal")`` the next stage's,
as the environment wrote them.

Candidate goals never cross a stage boundary: a fetching transition is relabelled only with
next achieved goals of steps ``j >= t`` of its own stage (the catch step included: UAV
positions reached before or at the catch), a carrying one only with supply positions reached
while carrying that supply.

Learning signal, per kind of transition (``r``: reward, ``term``: bootstrap cut):

1. **Carrying at t** (an odd stage), real goal = target or a hindsight supply position:
   ``r = compute_reward(next achieved, goal)``, terminal on success, except a real-goal
   delivery that changes the stage (not the last pair's): ``r = 0`` and not terminal, so it
   bootstraps into the next pair's fetching value, as the catch does (3). With the real goal
   this is exactly the task's termination. ``delivery_bootstrap`` changes the intermediate
   deliveries: ``"none"`` makes the real one a terminal success of its stage, ``"all"`` makes a
   hindsight success of an intermediate carrying stage bootstrap too, from the state the
   environment would have written had the target lain at the hindsight goal (the next pair's
   one-hot and supply: the env's ``advance_pair``), so hindsight and real goals agree on what
   reaching a carrying-stage goal is worth.
2. **Pre-catch, hindsight goal** g' (a UAV position reached before/at the catch): with
   ``gsm_subgoal="catch"`` (default) g' is read as "a supply lying at g'": the sub-goal is
   reached only by a CATCH performed within ``catch_radius`` of g' (judged at the UAV's
   position before the move, ``"achieved_goal"`` at t, as the environment judges a real catch):
   ``r = 0`` and terminal then, else ``r = -1``. ``("next", "desired_goal") = g'``. With
   ``gsm_subgoal="reach"`` (the original code's reading) any action that ends within the goal
   radius of g' succeeds: ``r = compute_reward(next achieved, g')``.
3. **Pre-catch (an even stage), real goal** (the supply): the goal is *acquiring* the supply,
   which happens only on the catch transition. Non-catch steps get ``r = -1`` and are not terminal
   (except out of bounds), so they bootstrap from the next pre-catch state with the same goal.
   The catch transition gets ``r = 0`` (the goal it is trained on, the supply, is acquired; the
   env writes it as the next achieved goal) and is **not** terminal: it bootstraps from the next
   state with the next stage's goal, ``Q(s_{t+1}, target)``, exactly as the environment wrote
   ``("next", "desired_goal")``.

Why (3): the real-goal chain then estimates the task's own value function (the stage-1 value
is the cost of reaching and catching the supply *plus* the discounted stage-2 value from where
the catch happened), which is what the greedy policy needs to prefer catching and delivering.
Rewarding ``compute_reward(UAV position, supply) = 0`` on non-catch steps near the supply would
make parking next to the supply worth 0 forever (better than any delivery, whose value is
negative), and making the real stage-1 success terminal would cut the link to stage 2, so the
policy would have no reason to CATCH. The catch reward is 0 rather than the task's -1: the goal
the transition is trained on (the supply) is reached on it; the value differs from the task
return by at most one step's reward.

Why "catch" in (2): the networks cannot tell a hindsight goal g' from the real supply (both
are the stage-1 ``"desired_goal"``; the observation holds no supply position). Under "reach",
80 % of the stage-1 samples teach that flying through the goal with MOVE or TURN is worth 0
(terminal), while the real goal's chain (3) values the catch at ``γ·V_stage2 < 0``: near the
supply a greedy agent then prefers TURN over CATCH and circles the supply until time runs out.
That is what the relay task's runs under "reach" do (docs/goal_switching_subgoals.md has the
measurement). Under "catch" hindsight and real goals agree on what reaching the stage-1 goal
means: CATCH there.

Known approximation: a hindsight stage-1 success is terminal (value 0) while the real catch
bootstraps into the stage-2 value; both rank CATCH at the goal above flying on. Under the
``episode`` strategy a relabelled catch transition whose (earlier) goal was not reached
bootstraps from the carrying state with that goal.

Without GSM (conventional HER, the paper's baseline) the relay env writes achieved = supply and
desired = target at every step, and the rule is the plain one over the whole episode.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, get_args

import torch
from tensordict import TensorDict, TensorDictBase

from hermpdqn import keys

Strategy = Literal["future", "final", "episode", "none"]
STRATEGIES: tuple[str, ...] = get_args(Strategy)
GsmSubgoal = Literal["catch", "reach"]
GSM_SUBGOALS: tuple[str, ...] = get_args(GsmSubgoal)
DeliveryBootstrap = Literal["real", "none", "all"]
DELIVERY_BOOTSTRAPS: tuple[str, ...] = get_args(DeliveryBootstrap)
DEFAULT_CATCH_RADIUS: float = 0.09
"""The relay task's catch radius (``RelayNavigationEnv.catch_radius``, original code)."""

ComputeReward = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
AdvancePair = Callable[
    [torch.Tensor, torch.Tensor, torch.Tensor],
    tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
]
STATE_SUPPLIES: tuple[str, str] = ("state", "supplies")
"""The multi-stage relay task's supplies of all K pairs, ``[K, 2]`` per row."""

NEXT_ACHIEVED_GOAL = ("next", keys.ACHIEVED_GOAL)
NEXT_DESIRED_GOAL = ("next", keys.DESIRED_GOAL)
NEXT_REWARD = ("next", keys.REWARD)
NEXT_TERMINATED = ("next", keys.TERMINATED)
NEXT_TRUNCATED = ("next", keys.TRUNCATED)
NEXT_DONE = ("next", keys.DONE)
NEXT_SUCCESS = ("next", keys.SUCCESS)
NEXT_CARRYING = ("next", *keys.STATE_CARRYING)
DEFAULT_STAGE_KEY: tuple[str, str] = tuple(keys.STATE_CARRYING)  # type: ignore[assignment]
"""Where the relay task keeps its goal-switching stage (``RelayNavigationEnv.stage_key``)."""

# Diagnostics written into every relabelled sample (cheap, and what the tests check).
RELABELLED: tuple[str, str] = ("hindsight", "relabelled")
GOAL_INDEX: tuple[str, str] = ("hindsight", "goal_index")


def _put(td: TensorDictBase, key: str, value: torch.Tensor) -> None:
    """``td.set(key, value)`` without TensorDict's re-validation, for a plain TensorDict.

    Deliberately private tensordict API (``_set_str(validated=True)``): every value written here
    is [B, ...] by construction (from the batch's own entries), and the ~8 validated sets per
    sample are a large part of the relabelling's cost (cProfile on the relay keys).
    """
    if type(td) is TensorDict:
        td._set_str(key, value, inplace=False, validated=True)
    else:
        td.set(key, value)


def relabel_probability(k: int) -> float:
    """Fraction of sampled transitions that get a hindsight goal: ``1 - 1 / (1 + k)``.

    Storing k relabelled copies beside each real transition (Algorithm 1) makes a uniform draw
    hit a copy with this probability; relabelling at sample time with it is equivalent.
    """
    return k / (1.0 + k)


def segment_offsets(
    episode_id: torch.Tensor, stage: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row offsets back to the start (``lo``) and forward to the end (``hi``) of its segment.

    Rows are consecutive steps of whole episodes (``episode_id`` non-decreasing, shape [L]). A
    segment is an episode, or with goal switching (``stage`` given, shape [L] bool) a maximal
    run of steps of one episode with the same stage. Vectorised: no per-row Python.
    """
    n = episode_id.shape[0]
    boundary = torch.ones(n, dtype=torch.bool, device=episode_id.device)
    if n > 1:
        change = episode_id[1:] != episode_id[:-1]
        if stage is not None:
            change = change | (stage[1:] != stage[:-1])
        boundary[1:] = change
    seg = torch.cumsum(boundary.long(), 0) - 1
    starts = torch.nonzero(boundary).squeeze(-1)
    ends = torch.cat([starts[1:] - 1, starts.new_tensor([n - 1])])
    row = torch.arange(n, device=episode_id.device)
    return row - starts[seg], ends[seg] - row


class HindsightRelabeller:
    """Relabels a sampled batch of transitions with hindsight goals (paper §4.2, Algorithm 1).

    Args:
        compute_reward: ``(achieved_goal, desired_goal) -> Tensor[..., 1]``, 0.0 within the goal
            radius else -1.0 (the environment's ``compute_reward``, eqs. 6-7).
        strategy: ``"future"`` (default), ``"final"``, ``"episode"`` or ``"none"``.
        k: hindsight goals per real transition in Algorithm 1; relabel probability k / (1 + k).
        successes_terminate: whether reaching the goal ends an episode in the environment.
        goal_switching: relabel by stage (GSM, relay); see the module docstring.
        terminal_on_relabelled_success: ``False`` reproduces the original code (relabelled
            transitions keep the environment's terminal flag).
        gsm_subgoal: with goal switching, what reaching a hindsight stage-1 goal means:
            ``"catch"`` (default: a CATCH within ``catch_radius`` of it) or ``"reach"`` (ending a
            step within the goal radius, the original code); see the module docstring.
        catch_radius: distance within which a CATCH attaches the supply (relay: 0.09).
        catch_action: index of the CATCH action (``keys.CATCH``).
        failures_under_every_goal: a transition whose step ended the episode without success
            (a goal-independent failure: leaving the arena, a no-fly zone) keeps reward -1 and
            stays terminal under every goal; otherwise a hindsight goal at the failure's own end
            point (``future`` draws it for the last step of every failed episode) counts as
            reached, teaching that the failure reaches a goal.
        stage_key: with goal switching, where a transition's stage lies (the env's
            ``stage_key``: ``("state", "carrying")`` for the relay task, ``("state", "stage")``
            for the multi-stage relay task); even stages fetch, odd stages carry.
        delivery_bootstrap: with several pairs, which deliveries that are not the last pair's
            bootstrap into the next pair's fetching value: ``"real"`` (default; case 1 of the
            module docstring: real-goal deliveries bootstrap, hindsight successes of a carrying
            stage are terminal), ``"none"`` (every delivery is a terminal success of its stage)
            or ``"all"`` (a hindsight success of an intermediate carrying stage bootstraps too,
            from the state the environment would have written had the target lain at the
            hindsight goal: ``advance_pair``). Under ``"real"`` the networks, which cannot tell a
            hindsight goal from a real target, learn that reaching a carrying-stage goal is worth
            0 from the hindsight rows and ``γ·V(next pair)`` from the real ones, so flying on
            beside a real target can look better than delivering to it; ``"all"`` makes both
            agree.
        advance_pair: with ``delivery_bootstrap="all"``, the environment's
            ``advance_pair(next_observation, stage, supplies) -> (observation, desired_goal,
            stage, has_next)``: what it writes after a delivery at the same position
            (:meth:`~hermpdqn.envs.MultiRelayNavigationEnv.advance_pair`).
    """

    def __init__(
        self,
        compute_reward: ComputeReward,
        *,
        strategy: Strategy = "future",
        k: int = 4,
        successes_terminate: bool = True,
        goal_switching: bool = False,
        terminal_on_relabelled_success: bool = True,
        gsm_subgoal: GsmSubgoal = "catch",
        catch_radius: float = DEFAULT_CATCH_RADIUS,
        catch_action: int = keys.CATCH,
        stage_key: tuple[str, ...] = DEFAULT_STAGE_KEY,
        failures_under_every_goal: bool = False,
        delivery_bootstrap: DeliveryBootstrap = "real",
        advance_pair: AdvancePair | None = None,
    ) -> None:
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy={strategy!r} is not one of {STRATEGIES}")
        if isinstance(k, bool) or not isinstance(k, int) or k < 0:
            raise ValueError(f"k={k!r} must be an int >= 0 (hindsight goals per transition)")
        if delivery_bootstrap not in DELIVERY_BOOTSTRAPS:
            raise ValueError(
                f"delivery_bootstrap={delivery_bootstrap!r} is not one of {DELIVERY_BOOTSTRAPS}"
            )
        if delivery_bootstrap == "all" and advance_pair is None:
            raise ValueError("delivery_bootstrap='all' needs the env's advance_pair")
        if gsm_subgoal not in GSM_SUBGOALS:
            raise ValueError(f"gsm_subgoal={gsm_subgoal!r} is not one of {GSM_SUBGOALS}")
        if not (isinstance(catch_radius, int | float) and catch_radius > 0):
            raise ValueError(f"catch_radius={catch_radius!r} must be a positive number")
        if not callable(compute_reward):
            raise TypeError(f"compute_reward={compute_reward!r} is not callable")
        self.compute_reward = compute_reward
        self.strategy: Strategy = strategy
        self.k = k
        self.successes_terminate = bool(successes_terminate)
        self.goal_switching = bool(goal_switching)
        self.terminal_on_relabelled_success = bool(terminal_on_relabelled_success)
        self.gsm_subgoal: GsmSubgoal = gsm_subgoal
        self.catch_radius = float(catch_radius)
        self.catch_action = int(catch_action)
        self.failures_under_every_goal = bool(failures_under_every_goal)
        self.delivery_bootstrap: DeliveryBootstrap = delivery_bootstrap
        self.advance_pair = advance_pair
        self.stage_key: tuple[str, ...] = (
            (stage_key,) if isinstance(stage_key, str) else tuple(stage_key)
        )

    @property
    def active(self) -> bool:
        """Whether sampling rewrites anything (``strategy != "none"``)."""
        return self.strategy != "none"

    @property
    def in_keys(self) -> list[tuple[str, ...]]:
        """The keys of a sampled batch that :meth:`relabel` reads (none if not :attr:`active`).

        The root reward is rewritten where a batch has one, so it is listed too (optional).
        """
        if not self.active:
            return []
        nxt = "next"
        out = [
            (keys.DESIRED_GOAL,),
            (keys.REWARD,),
            (nxt, keys.DESIRED_GOAL),
            (nxt, keys.ACHIEVED_GOAL),
            (nxt, keys.TERMINATED),
            (nxt, keys.TRUNCATED),
        ]
        if self.terminal_on_relabelled_success or self.failures_under_every_goal:
            out.append((nxt, keys.SUCCESS))
        if self.goal_switching:
            out += [self.stage_key, (nxt, *self.stage_key)]
            if self.gsm_subgoal == "catch":
                out += [(keys.ACHIEVED_GOAL,), tuple(keys.ACTION_TYPE)]
            if self.delivery_bootstrap == "all":
                out += [(nxt, keys.OBSERVATION), STATE_SUPPLIES]
        return out

    def goal_offsets(
        self, lo: torch.Tensor, hi: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw, for each sampled step, the offset ``j - t`` of its goal step and the relabel mask.

        ``lo``/``hi`` [B]: offsets back to the start and forward to the end of the candidate
        segment. One uniform per sample for the mask and one for the step: ``floor(u * n)``
        is uniform over ``n`` candidates.
        """
        b = lo.shape[0]
        u = torch.rand(2, b, generator=generator, device=lo.device)
        mask = u[0] < relabel_probability(self.k)
        if self.strategy == "future":
            off = (u[1] * (hi + 1)).long()
        elif self.strategy == "final":
            off = hi.long()
        else:  # "episode"
            off = (u[1] * (lo + hi + 1)).long() - lo
        # floor(u * n) may round up to n when u is within float eps of 1.
        off = torch.minimum(off, hi.long())
        return off, mask

    def relabel(
        self, batch: TensorDictBase, new_goal: torch.Tensor, mask: torch.Tensor
    ) -> TensorDictBase:
        """Rewrite goals, reward and terminal flags of ``batch`` [B] in place and return it.

        ``new_goal`` [B, goal_dim]: the candidate hindsight goal of each row; ``mask`` [B]:
        which rows take it (the others keep their real goal).
        """
        # String-key gets/sets on the "next" sub-TensorDict: nested-key access costs several
        # times more per call, and this runs once per gradient step.
        nxt = batch.get("next")
        m = mask.unsqueeze(-1)
        goal = torch.where(m, new_goal, batch.get(keys.DESIRED_GOAL))
        next_goal = torch.where(m, new_goal, nxt.get(keys.DESIRED_GOAL))
        reward = self.compute_reward(nxt.get(keys.ACHIEVED_GOAL), goal).to(torch.float32)
        reached = reward == 0
        if self.goal_switching:
            stage, next_stage = batch.get(self.stage_key), nxt.get(self.stage_key)
            # even stages fetch a supply; a stage change is the catch or a delivery that
            # moves on to the next pair (bool stages: the relay task's carrying flag)
            pre_catch = (stage.long() % 2) == 0
            changes = next_stage != stage
            catch = changes & pre_catch
            # A real-goal delivery that changes the stage is not terminal (case 1), unless
            # deliveries do not bootstrap; hindsight successes and the last delivery are.
            bootstraps = catch if self.delivery_bootstrap == "none" else changes
            reached = reached & (m | ~bootstraps)
            if self.delivery_bootstrap == "all" and self.advance_pair is not None:
                # A hindsight success of an intermediate carrying stage: the delivery had the
                # target lain at the goal, bootstrapping into the next pair as a real one does.
                obs, supply, after, has_next = self.advance_pair(
                    nxt.get(keys.OBSERVATION), stage, batch.get(STATE_SUPPLIES)
                )
                delivered = reached & m & ~pre_catch & has_next
                reached = reached & ~delivered
                _put(nxt, keys.OBSERVATION, torch.where(delivered, obs, nxt.get(keys.OBSERVATION)))
                next_goal = torch.where(delivered, supply, next_goal)
                nxt.set(self.stage_key, torch.where(delivered, after, next_stage))
            if self.gsm_subgoal == "catch":
                # Stage-1 hindsight goal (case 2): reached by a CATCH within catch_radius of it,
                # judged where the UAV performs the CATCH (its position before the move).
                gap = batch.get(keys.ACHIEVED_GOAL) - goal
                near = (gap * gap).sum(-1, keepdim=True) < self.catch_radius**2
                action_type = batch.get(keys.ACTION).get("action_type").reshape(near.shape)
                caught = near & (action_type == self.catch_action)
                # Stage 1: success = the sub-goal caught (hindsight rows) or the real catch
                # (case 3: -1 per step, 0 on the catch, which bootstraps into the stage-2 value
                # instead of ending the episode); only hindsight successes are terminal.
                stage1_success = torch.where(m, caught, catch)
                reward = torch.where(pre_catch, stage1_success.to(torch.float32) - 1.0, reward)
                reached = torch.where(pre_catch, caught & m, reached)
            else:
                pre_catch_real = pre_catch & ~m
                # Stage-1 real goal (case 3), as above; hindsight rows keep compute_reward.
                reward = torch.where(pre_catch_real, catch.to(torch.float32) - 1.0, reward)
                reached = reached & ~pre_catch_real
        terminated = nxt.get(keys.TERMINATED)
        if self.failures_under_every_goal:
            # terminated without success: the env's goal-independent failures
            failed = terminated & ~nxt.get(keys.SUCCESS)
            reward = torch.where(failed, -1.0, reward)
            reached = reached & ~failed
        if self.terminal_on_relabelled_success:
            # Out-of-bounds termination is goal-independent; success termination follows the goal.
            terminated = terminated & ~nxt.get(keys.SUCCESS)
            if self.successes_terminate:
                terminated = terminated | reached
        _put(batch, keys.DESIRED_GOAL, goal)
        if batch.get(keys.REWARD, None) is not None:
            _put(batch, keys.REWARD, reward)
        _put(nxt, keys.DESIRED_GOAL, next_goal)
        _put(nxt, keys.REWARD, reward)
        _put(nxt, keys.TERMINATED, terminated)
        _put(nxt, keys.DONE, terminated | nxt.get(keys.TRUNCATED))
        batch.set(RELABELLED, m)
        return batch

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(strategy={self.strategy!r}, k={self.k}, "
            f"successes_terminate={self.successes_terminate}, goal_switching={self.goal_switching}, "
            f"terminal_on_relabelled_success={self.terminal_on_relabelled_success}, "
            f"gsm_subgoal={self.gsm_subgoal!r}, catch_radius={self.catch_radius}, "
            f"stage_key={self.stage_key!r}, "
            f"failures_under_every_goal={self.failures_under_every_goal}, "
            f"delivery_bootstrap={self.delivery_bootstrap!r})"
        )
