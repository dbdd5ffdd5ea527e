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
from hermpdqn.data.protocol import PlainReplay, ReplayBufferProtocol, check_replay_buffer
from hermpdqn.data.storage import EpisodeMemmapStorage, EpisodeTensorStorage, EpisodeWriter

__all__ = [
    "STRATEGIES",
    "EpisodeMemmapStorage",
    "EpisodeSampler",
    "EpisodeTensorStorage",
    "EpisodeWriter",
    "EpisodesWritten",
    "HindsightRelabeller",
    "HindsightReplayBuffer",
    "PlainReplay",
    "ReplayBufferProtocol",
    "Strategy",
    "check_replay_buffer",
    "relabel_probability",
    "segment_offsets",
]
