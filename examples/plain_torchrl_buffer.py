"""A plain torchrl replay buffer (no hindsight relabelling) behind the trainer's buffer protocol,
with one override: ``replay._target_=hermpdqn.data.PlainReplay``.

    python examples/plain_torchrl_buffer.py [episodes] [overrides...]
"""

from __future__ import annotations

import sys

import hermpdqn

if __name__ == "__main__":
    episodes = sys.argv[1] if len(sys.argv) > 1 else "300"
    result = hermpdqn.train_agent(
        env="direct",
        algo="mpdqn",
        overrides=[
            f"episodes={episodes}",
            "replay._target_=hermpdqn.data.PlainReplay",
            "logger=none",
            *sys.argv[2:],
        ],
    )
    print(
        f"plain torchrl buffer: success rate {result.final_eval['success_rate']:.3f} in {result.run_dir}"
    )
