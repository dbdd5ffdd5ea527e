"""Hindsight replay (paper §4.2-4.3): the relabelling rule and the replay buffer."""

from __future__ import annotations

from hermpdqn.data.buffer import EpisodeSampler, EpisodesWritten, HindsightReplayBuffer
from hermpdqn.data.hindsight import (
    STRATEGIES,
    HindsightRelabeller,
    Strategy,
    relabel_probability,
    segment_offsets,
)

__all__ = [
    "STRATEGIES",
    "EpisodeSampler",
    "EpisodesWritten",
    "HindsightRelabeller",
    "HindsightReplayBuffer",
    "Strategy",
    "relabel_probability",
    "segment_offsets",
]
