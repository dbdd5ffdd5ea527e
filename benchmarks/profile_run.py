"""Where a training run's time goes: environment, policy inference, collector, replay, updates.

Runs one training run in-process, built exactly as ``python -m hermpdqn.train`` builds it
(:class:`hermpdqn.app.trainer.Trainer` from the composed Hydra config), with wall-clock timers
wrapped around the parts of Algorithm 1's loop:

- ``env step`` / ``env reset``: the training environment's ``_step`` / ``_reset`` (the batched
  dynamics, reward and GSM logic);
- ``policy inference``: the ε-greedy policy's forward (goal features, actor, Q-network, argmax,
  exploration);
- ``replay write``: ``extend_trajectories`` (per-env episode assembly, bookkeeping, storage);
- ``replay sampling + relabelling``: ``sample_minibatches`` (one call per episode);
- ``update``: ``Agent.update_many`` (losses, gradients, Adam, soft updates), once per episode,
  its calls counted per gradient step;
- ``periodic evaluation`` and ``checkpoints``;
- ``collector and loop overhead``: the rest of the training loop (TorchRL's collector
  bookkeeping, TensorDict plumbing, the trainer's counters and logging).

The timers add about a microsecond per call. Run:
``python benchmarks/profile_run.py [--env direct] [--algo hermpdqn] [--episodes N]
[--num-envs 8] [--compile-update auto|true|false] [--no-write]``; writes its RESULTS.md section
``profile_run_<env>`` (one per env preset and ``--compile-update`` other than auto). A full direct run takes about 2 minutes alone on
the 2-core machine; use ``--episodes`` for the relay task (30 000 episodes take ~15 minutes).
"""

from __future__ import annotations

import argparse
import functools
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from benchmarks._results import check_section_tag, update_section  # noqa: E402
from hermpdqn.app.config import register_configs, validate  # noqa: E402
from hermpdqn.app.metrics import RunLogger  # noqa: E402
from hermpdqn.app.trainer import Trainer  # noqa: E402

COMPILE = {"auto": "null", "true": "true", "false": "false"}


class Timers:
    """Accumulated seconds and calls per named part."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}

    def wrap(
        self,
        name: str,
        fn: Callable[..., Any],
        count: Callable[..., int] | None = None,
    ) -> Callable[..., Any]:
        """``fn`` timed under ``name``; a call counts ``count(*args)`` calls (default 1)."""
        self.seconds.setdefault(name, 0.0)
        self.calls.setdefault(name, 0)

        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - t0
                self.calls[name] += 1 if count is None else count(*args)

        return timed


def instrument(trainer: Trainer, timers: Timers) -> None:
    """Wrap the trainer's parts in timers (instance attributes shadow the methods)."""
    env, agent, replay = trainer.env, trainer.agent, trainer.replay
    env._step = timers.wrap("env step", env._step)  # type: ignore[method-assign]
    env._reset = timers.wrap("env reset", env._reset)  # type: ignore[method-assign]
    policy = agent.exploration_policy
    policy.forward = timers.wrap("policy inference", policy.forward)  # type: ignore[method-assign]
    replay.extend_trajectories = timers.wrap("replay write", replay.extend_trajectories)
    if getattr(replay, "sample_minibatches", None) is not None:
        replay.sample_minibatches = timers.wrap(
            "replay sampling + relabelling", replay.sample_minibatches
        )
    # The trainer runs an episode's U steps through update_many: timed per call, counted per step.
    agent.update_many = timers.wrap(  # type: ignore[method-assign]
        "update", agent.update_many, count=lambda batches: len(batches)
    )
    trainer.evaluate = timers.wrap("periodic evaluation", trainer.evaluate)  # type: ignore[method-assign]
    trainer.save = timers.wrap("checkpoints", trainer.save)  # type: ignore[method-assign]


def profile(overrides: list[str]) -> tuple[dict[str, Any], Timers, float]:
    """Train one run with ``overrides``; return (run counters, timers, training-loop seconds)."""
    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    schema = validate(cfg)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(resolved, dict)
    with tempfile.TemporaryDirectory(prefix="hermpdqn-profile-") as tmp:
        trainer = Trainer(schema, tmp, resolved)
        timers = Timers()
        instrument(trainer, timers)
        logger = RunLogger(tmp, backend="none")
        t0 = time.perf_counter()
        try:
            trainer.train(logger)
        finally:
            logger.close()
        loop_s = time.perf_counter() - t0
    c = trainer.counters
    return {"episodes": c.episodes, "env_steps": c.env_steps, "updates": c.updates}, timers, loop_s


def table(counters: dict[str, Any], timers: Timers, loop_s: float) -> list[str]:
    lines = [
        "| part | seconds | share of the loop | calls | µs / call |",
        "|---|---|---|---|---|",
    ]
    measured = 0.0
    for name, sec in sorted(timers.seconds.items(), key=lambda kv: -kv[1]):
        n = timers.calls[name]
        if n == 0:  # e.g. no periodic evaluation in a short run
            continue
        measured += sec
        lines.append(f"| {name} | {sec:.1f} | {sec / loop_s:.1%} | {n} | {sec / n * 1e6:.0f} |")
    rest = loop_s - measured
    lines.append(
        f"| collector and loop overhead (the rest) | {rest:.1f} | {rest / loop_s:.1%} | — | — |"
    )
    lines.append(f"| **training loop** | **{loop_s:.1f}** | 100 % | — | — |")
    lines += [
        "",
        f"{counters['episodes']} episodes, {counters['env_steps']} env steps, "
        f"{counters['updates']} gradient steps.",
    ]
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="direct", help="conf/env preset (default: direct)")
    p.add_argument("--algo", default="hermpdqn")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, help="default: the preset's (paper) budget")
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--compile-update", choices=list(COMPILE), default="auto")
    p.add_argument(
        "--override",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an extra Hydra override (repeatable), e.g. optim.matmul_precision=bfloat16",
    )
    p.add_argument("--section-tag", default=None, help="appended to the RESULTS.md section")
    p.add_argument("--no-write", action="store_true", help="print only, no RESULTS.md section")
    args = p.parse_args(argv)
    check_section_tag(args.section_tag)
    torch.set_num_threads(1)
    overrides = [
        f"env={args.env}",
        f"algo={args.algo}",
        f"seed={args.seed}",
        f"num_envs={args.num_envs}",
        f"optim.compile_update={COMPILE[args.compile_update]}",
        "num_threads=1",
        "logger=none",
        "progress=false",
        "eval_episodes=0",
    ]
    if args.episodes is not None:
        overrides.append(f"episodes={args.episodes}")
    overrides += args.override
    counters, timers, loop_s = profile(overrides)
    body = "\n".join(
        [
            f"`{args.algo}` on `{args.env}`, {counters['episodes']} episodes, "
            f"`num_envs={args.num_envs}`, `optim.compile_update={COMPILE[args.compile_update]}`"
            + "".join(f", `{o}`" for o in args.override)
            + f", seed {args.seed}, one process, one torch thread. Wall-clock of the training loop "
            "(final evaluation excluded) split by part.",
            "",
            *table(counters, timers, loop_s),
        ]
    )
    print(body)
    if not args.no_write:
        suffix, shown = "", [args.env]
        if args.compile_update != "auto":
            suffix += f"_compile_{args.compile_update}"
            shown.append(f"optim.compile_update={args.compile_update}")
        if args.section_tag:
            suffix += f"_{args.section_tag}"
            shown.append(args.section_tag)
        title = f"Where a training run's time goes ({', '.join(shown)})"
        update_section(f"profile_run_{args.env}{suffix}", title, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
