"""Hindsight replay (paper §4.2-4.3): the relabelling rule, the replay buffer, and the
counterfactual no-fly zones of the obstacle tasks."""

from __future__ import annotations

from hermpdqn.data.buffer import (
    EpisodeSampler,
    EpisodesWritten,
    HindsightReplayBuffer,
    Minibatches,
)
from hermpdqn.data.hindsight import (
    STRATEGIES,
    HindsightRelabeller,
    Strategy,
    relabel_probability,
    segment_offsets,
)
from hermpdqn.data.protocol import PlainReplay, ReplayBufferProtocol, check_replay_buffer
from hermpdqn.data.storage import EpisodeMemmapStorage, EpisodeTensorStorage, EpisodeWriter
from hermpdqn.data.zones import ZoneRelabeller

__all__ = [
    "STRATEGIES",
    "EpisodeMemmapStorage",
    "EpisodeSampler",
    "EpisodeTensorStorage",
    "EpisodeWriter",
    "EpisodesWritten",
    "HindsightRelabeller",
    "HindsightReplayBuffer",
    "Minibatches",
    "PlainReplay",
    "ReplayBufferProtocol",
    "Strategy",
    "ZoneRelabeller",
    "check_replay_buffer",
    "relabel_probability",
    "segment_offsets",
]
