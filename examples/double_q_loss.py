"""A custom loss: a double-Q target (van Hasselt et al. 2016) on top of PDQNLoss.

The online Q-network picks the next action, the target network scores it, instead of the
target network's own max (paper eq. 14). Run it with the training app:

    PYTHONPATH=examples python -m hermpdqn.train loss._target_=double_q_loss.DoubleQLoss

or as a script (a short direct run): ``python examples/double_q_loss.py [episodes] [overrides...]``.
"""

from __future__ import annotations

import sys

import torch
from torch import Tensor

from hermpdqn.objectives import PDQNLoss


class DoubleQLoss(PDQNLoss):
    """PDQNLoss with the next action chosen by the online networks and valued by the targets."""

    def td_target(self, next_features: Tensor, reward: Tensor, terminated: Tensor) -> Tensor:
        """Eq. 14 with the double-Q choice: r + γ·(1 - terminated)·Q'(s', argmax_k Q(s', k, x(s')))."""
        with torch.no_grad():
            online_params = self._actor(self.actor_network_params, next_features)
            online_q = self._qvalues(self.qvalue_network_params, next_features, online_params)
            target_params = self._actor(self.target_actor_network_params, next_features)
            target_q = self._qvalues(
                self.target_qvalue_network_params, next_features, target_params
            )
            next_value = target_q.gather(-1, online_q.argmax(-1, keepdim=True)).squeeze(-1)
        target = self.bootstrap(reward, terminated, next_value)
        if self.target_bounds is not None:
            target = target.clamp(*self.target_bounds)
        return target


if __name__ == "__main__":
    import hermpdqn

    episodes = sys.argv[1] if len(sys.argv) > 1 else "300"
    result = hermpdqn.train_agent(
        env="direct",
        overrides=[
            f"episodes={episodes}",
            "loss._target_=double_q_loss.DoubleQLoss",
            "logger=none",
            *sys.argv[2:],
        ],
    )
    print(
        f"double-Q target: success rate {result.final_eval['success_rate']:.3f} in {result.run_dir}"
    )
