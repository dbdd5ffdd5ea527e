"""A custom buffer: hindsight replay with the "final" strategy only (Andrychowicz et al. 2017),
as a subclass of the project's buffer that fixes its strategy whatever the config says.

    PYTHONPATH=examples python -m hermpdqn.train replay._target_=final_only_buffer.FinalOnlyBuffer

or as a script (a short direct run): ``python examples/final_only_buffer.py [episodes] [overrides...]``.
"""

from __future__ import annotations

import sys
from typing import Any

from hermpdqn.data import HindsightReplayBuffer


class FinalOnlyBuffer(HindsightReplayBuffer):
    """Relabel with the episode's final achieved goal (``strategy="final"``), k = 1."""

    def __init__(self, **kwargs: Any) -> None:
        kwargs.update(strategy="final", k=1)
        super().__init__(**kwargs)


if __name__ == "__main__":
    import hermpdqn

    episodes = sys.argv[1] if len(sys.argv) > 1 else "300"
    result = hermpdqn.train_agent(
        env="direct",
        overrides=[
            f"episodes={episodes}",
            "replay._target_=final_only_buffer.FinalOnlyBuffer",
            "logger=none",
            *sys.argv[2:],
        ],
    )
    print(
        f"final-only hindsight: success rate {result.final_eval['success_rate']:.3f} in {result.run_dir}"
    )
