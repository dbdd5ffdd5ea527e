"""Test-wide settings: one torch thread (2 shared cores), W&B disabled, quiet Hydra."""

from __future__ import annotations

import os

os.environ.setdefault("WANDB_MODE", "disabled")
os.environ.setdefault("WANDB_SILENT", "true")

import torch

torch.set_num_threads(1)
