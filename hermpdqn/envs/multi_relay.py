"""The multi-stage relay task (the paper's §5.2 future work): K supply–target pairs, in order.

The paper ends §5.2 with "the multi-goal relay navigation task can be completed by expanding the
goal space". Here the UAV catches supply 1, delivers it to target 1, then supply 2 becomes the
goal, and so on; the episode succeeds with the last delivery. Each pair is the relay task's
(:class:`~hermpdqn.envs.RelayNavigationEnv`): same dynamics, catch rule, radii and draw rules,
and the goal switch runs over 2K stages instead of 2.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torchrl.data import Bounded, Unbounded

from hermpdqn.envs.base import START_CLEARANCE, TARGET_HALF_WIDTH, any_true, as_float
from hermpdqn.envs.relay import RelayNavigationEnv, _blend

__all__ = ["MAX_PAIRS", "STEPS_PER_PAIR", "MultiRelayNavigationEnv"]

MAX_PAIRS: int = 4
"""Most supply–target pairs an episode may hold."""
STEPS_PER_PAIR: int = 100
"""The default horizon is this many steps per pair (the relay task's 100 for one pair)."""
_CARRY_FEATURE: int = 5
"""Where the observation holds the carrying flag (``[x, y, v, cos θ, sin θ, carrying, …]``)."""


class MultiRelayNavigationEnv(RelayNavigationEnv):
    """Batched multi-stage relay navigation: K supply–target pairs done in order.

    Stage ``2i`` (i = 0..K-1): fetch supply i (desired goal = supply i with goal switching);
    stage ``2i + 1``: carry it to target i (desired goal = target i). Delivering supply i
    within ``goal_radius`` of target i, for i < K − 1, moves the episode to stage ``2i + 2``:
    the UAV lets the supply go (it stays delivered), nothing terminates and the reward is −1
    as on any other step; the last delivery is the episode's success (reward 0, terminated).
    The reward is thus eq. 7 of the whole task: only the final delivery is a success.

    Draws per episode: every pair by the relay task's rules (target ~ U([-0.9, 0.9]²), its
    supply ~ U([-0.9, 0.9]²) re-drawn while within 0.06 of that target), the UAV's start as in
    the relay task. Pair 0 is drawn exactly as :class:`RelayNavigationEnv` draws its pair, the
    other pairs after it.

    Observation ``[x, y, v, cos θ, sin θ, carrying, t / time_scale, one-hot(pair)]``
    (7 + K features, goal-independent, as the relay task's plus the pair index); the
    current pair's supply and target reach the agent through the goal keys, as in the relay
    task, whose distance features the goal-feature module derives from them.

    ``("state", "stage")`` is the stage index ``2·pair + carrying`` (int64 ``[N, 1]``): the
    hindsight replay's :attr:`stage_key`. ``("state", "supply")`` and ``("state", "target")``
    are the current pair's; ``("state", "supplies")`` and ``("state", "targets")`` hold all K.

    Args:
        num_envs: number of UAVs simulated in parallel.
        device: torch device.
        pairs: K, the number of supply–target pairs (1..4; default 2).
        max_steps: episode length limit (default ``100 · pairs``).
        **relay_options: the relay task's options (``goal_switching``, ``catch_far_hovers``,
            ``negative_acceleration``, ``out_of_bounds_terminates``, ``time_scale``,
            ``obstacles``, ``seed``).
    """

    obs_dim: ClassVar[int] = 7  # plus K, set per instance
    stage_key: ClassVar[tuple[str, str]] = ("state", "stage")

    def __init__(
        self,
        num_envs: int = 1,
        device: torch.device | str = "cpu",
        *,
        pairs: int = 2,
        max_steps: int | None = None,
        **relay_options: Any,
    ) -> None:
        if isinstance(pairs, bool) or not isinstance(pairs, int) or not 1 <= pairs <= MAX_PAIRS:
            raise ValueError(f"pairs must be an int in 1..{MAX_PAIRS}, got {pairs!r}")
        self.pairs = pairs
        super().__init__(
            num_envs,
            device,
            max_steps=STEPS_PER_PAIR * pairs if max_steps is None else max_steps,
            **relay_options,
        )

    def _observation_size(self) -> int:
        return super()._observation_size() + self.pairs  # the pair's one-hot

    def _extra_repr_options(self) -> str:
        return f"pairs={self.pairs}, " + super()._extra_repr_options()

    def _state_specs(self, n: int) -> dict[str, Any]:
        specs = super()._state_specs(n)
        k, device = self.pairs, self.device
        specs["stage"] = Bounded(0, 2 * k - 1, shape=(n, 1), dtype=torch.int64, device=device)
        specs["supplies"] = Unbounded(shape=(n, k, 2), dtype=torch.float32, device=device)
        half = TARGET_HALF_WIDTH
        specs["targets"] = Bounded(-half, half, shape=(n, k, 2), dtype=torch.float32, device=device)
        return specs

    def _draw_initial_state(self, k: int) -> dict[str, torch.Tensor]:
        """Pair 0 and the start as the relay task draws them, then pairs 1..K-1 by its rules."""
        s = super()._draw_initial_state(k)
        targets, supplies = (
            [torch.stack((s["tx"], s["ty"]), -1)],
            [torch.stack((s["sx"], s["sy"]), -1)],
        )
        for _ in range(1, self.pairs):
            target = self._uniform((2, k), -TARGET_HALF_WIDTH, TARGET_HALF_WIDTH)
            supply = self._draw_supply(target[0], target[1])  # the relay task's rule
            targets.append(target.t())
            supplies.append(supply.t())
        s["targets"] = torch.stack(targets, 1).contiguous()  # [k, K, 2]
        s["supplies"] = torch.stack(supplies, 1).contiguous()
        s["pair"] = torch.zeros((k,), dtype=torch.float32, device=self.device)
        return s

    _shared_state: ClassVar[frozenset[str]] = RelayNavigationEnv._shared_state | {
        "targets",
        "supplies",
    }

    def _keep_clear(
        self, s: dict[str, torch.Tensor]
    ) -> list[tuple[torch.Tensor, torch.Tensor, float]]:
        clear = [(s["x"], s["y"], START_CLEARANCE)]
        for i in range(s["targets"].shape[1]):
            clear.append((s["targets"][:, i, 0], s["targets"][:, i, 1], self.goal_radius))
            clear.append((s["supplies"][:, i, 0], s["supplies"][:, i, 1], self.catch_radius))
        return clear

    def _output(self, s: dict[str, torch.Tensor], success: torch.Tensor) -> dict[str, Any]:
        out = super()._output(s, success)
        pair = s["pair"].long()
        one_hot = torch.nn.functional.one_hot(pair, self.pairs).to(torch.float32)
        out["observation"] = torch.cat((out["observation"], one_hot), -1)
        state = out["state"]
        state["stage"] = (2 * pair + (s["carry"] > 0.5).long()).unsqueeze(-1)
        state["supplies"] = s["supplies"]
        state["targets"] = s["targets"]
        return out

    def advance_pair(
        self, observation: torch.Tensor, stage: torch.Tensor, supplies: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """What the env writes after a delivery of the pair of ``stage`` at the same position.

        ``observation`` [B, F] (a carrying step's next observation), ``stage`` [B, 1],
        ``supplies`` [B, K, 2]. Returns the observation with the carrying flag cleared and the
        next pair's one-hot, the next pair's supply as the desired goal [B, 2], the next stage
        ``2·(pair + 1)`` [B, 1], and ``has_next`` [B, 1] (False for the last pair, whose rows are
        returned unchanged). Used by the hindsight replay (``delivery_bootstrap="all"``): had the
        target lain where the UAV is, the delivery would have moved on exactly like this.
        """
        pair = torch.div(stage.long(), 2, rounding_mode="floor")  # [B, 1]
        has_next = pair < self.pairs - 1
        nxt = torch.where(has_next, pair + 1, pair)
        base = RelayNavigationEnv.obs_dim
        obs = observation.clone()
        obs[:, _CARRY_FEATURE] = torch.where(has_next.squeeze(-1), 0.0, obs[:, _CARRY_FEATURE])
        one_hot = torch.nn.functional.one_hot(nxt.squeeze(-1), self.pairs).to(obs.dtype)
        obs[:, base : base + self.pairs] = one_hot
        supply = supplies.gather(1, nxt.unsqueeze(-1).expand(-1, 1, 2)).squeeze(1)
        return obs, supply, torch.where(has_next, 2 * nxt, stage.long()), has_next

    def _on_delivery(self, delivered: torch.Tensor) -> torch.Tensor:
        """The last pair's delivery is the success; an earlier one moves on to the next pair."""
        s = self._s
        last = s["pair"] >= self.pairs - 1
        advance = delivered & ~last
        if any_true(advance):
            on = as_float(advance)
            rows = torch.arange(self.num_envs, device=self.device)
            nxt = (s["pair"].long() + 1).clamp_max(self.pairs - 1)
            supply, target = s["supplies"][rows, nxt], s["targets"][rows, nxt]
            s["sx"] = _blend(on, supply[:, 0], s["sx"])
            s["sy"] = _blend(on, supply[:, 1], s["sy"])
            s["tx"] = _blend(on, target[:, 0], s["tx"])
            s["ty"] = _blend(on, target[:, 1], s["ty"])
            # "target" is shared with earlier outputs: replaced, never written in place
            s["target"] = torch.stack((s["tx"], s["ty"]), -1)
            s["carry"] = s["carry"] * (1.0 - on)
            s["pair"] = s["pair"] + on
        return delivered & last
