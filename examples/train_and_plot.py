"""Notebook-style: train through the Python API, plot the success curve, act with the policy.

    python examples/train_and_plot.py [episodes] [overrides...]

Writes ``success_curve.png`` into the run directory and prints the final success rate and the
first actions of the trained policy in the gymnasium facade.
"""

from __future__ import annotations

import json
import sys

import gymnasium
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

import hermpdqn

episodes = sys.argv[1] if len(sys.argv) > 1 else "300"
extra = sys.argv[2:]  # further overrides, e.g. a smaller evaluation

# 1. Train (the same configs as `python -m hermpdqn.train`).
result = hermpdqn.train_agent(
    env="direct", overrides=[f"episodes={episodes}", "logger=none", *extra]
)
print(f"success rate {result.final_eval['success_rate']:.3f} after {result.episodes} episodes")

# 2. The success curve from the run's metrics.jsonl.
records = [json.loads(line) for line in (result.run_dir / "metrics.jsonl").read_text().splitlines()]
train = [
    (r["episode"], r["train/success_rate_100"]) for r in records if "train/success_rate_100" in r
]
evals = [(r["episode"], r["eval/success_rate"]) for r in records if "eval/success_rate" in r]
fig, ax = plt.subplots(figsize=(6, 3.5))
ax.plot(*zip(*train, strict=True), label="training, last 100 episodes")
if evals:
    ax.plot(*zip(*evals, strict=True), "o-", label="greedy evaluation")
ax.set(xlabel="training episodes", ylabel="success rate", ylim=(0, 1))
ax.legend()
fig.tight_layout()
fig.savefig(result.run_dir / "success_curve.png", dpi=100)
print(f"curve: {result.run_dir / 'success_curve.png'}")

# 3. Act with the trained policy in the gymnasium facade.
policy = hermpdqn.load_policy(result.run_dir / "policy.pt")
actor = hermpdqn.GymnasiumPolicy(policy)
env = gymnasium.make("hermpdqn/DirectNavigation-v0")
obs, _ = env.reset(seed=0)
for step in range(3):
    action = actor.predict(obs)
    obs, reward, terminated, truncated, _ = env.step(action)
    print(
        f"step {step}: action {action['action_type']} {action['action_params'].round(2)}, reward {reward}"
    )
    if terminated or truncated:
        break
