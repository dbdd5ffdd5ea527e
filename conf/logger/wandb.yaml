# W&B logging, offline by default (no network needed; `wandb sync` uploads later).
# `logger.mode=online` when you have network, `logger=none` for no W&B at all.
backend: wandb
mode: offline
project: hermpdqn
group: null
name: null
