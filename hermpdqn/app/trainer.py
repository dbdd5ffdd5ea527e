"""The training loop of HER-MPDQN and its baselines (paper Algorithm 1), resumable exactly.

One run, read top to bottom in :meth:`Trainer.train`:

1. a TorchRL :class:`~torchrl.collectors.Collector` steps the batched environment with the
   ε-greedy policy (``num_envs`` UAVs side by side, ``steps_per_batch`` steps each per batch);
2. the batch goes to the hindsight replay buffer, which keeps per-environment partial episodes
   and stores complete ones only (so hindsight goals can come from the whole episode);
3. for every episode completed in the batch, in order: U gradient steps (U = 40 direct,
   ⌊0.1·(T − 1)⌋ + 1 relay), each a sampled, relabelled minibatch → Q loss + actor loss → two
   optimisers → soft target updates; then ε moves on by one episode;
4. at episode boundaries: metrics, periodic greedy evaluation on fixed seeds, checkpoints.

Everything random draws from generators that the checkpoint stores (networks via torch's global
RNG, the environment's, the exploration module's and the replay buffer's own generators), and the
checkpoint also stores the environment's physical state and the collector's pending step, so
training 2K episodes straight equals training K, stopping, resuming and training K more.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import signal
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

from hermpdqn.app import factory
from hermpdqn.app.agent import Agent
from hermpdqn.app.checkpoint import (
    CheckpointError,
    load_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
)
from hermpdqn.app.config import ConfigError, TrainConfig, validate
from hermpdqn.app.evaluation import (
    EVAL_KEYS,
    STAGE_BREAKDOWN_KEY,
    STAGED_EVAL_KEYS,
    evaluate_policy,
)
from hermpdqn.app.heap import freeze_new_objects, frozen_heap
from hermpdqn.app.metrics import RunLogger, check_wandb_online, resolve_wandb_mode
from hermpdqn.app.progress import EvaluationProgress, TrainingProgress
from hermpdqn.app.resources import check_run_fits, peak_rss_bytes, rss_bytes
from hermpdqn.app.run_dir import (
    RESUME_OVERRIDABLE,
    RunDirLock,
    check_fresh_run_dir,
    check_resume_overrides,
    override_keys,
    remove_stale_temp_files,
    truncate_metrics,
    write_json_atomic,
)
from hermpdqn.app.seeding import capture_global_rng, restore_global_rng, seed_everything
from hermpdqn.data.protocol import check_replay_buffer
from hermpdqn.objectives.cpuinfo import isa_caps
from hermpdqn.objectives.mkl_dispatch import mkl_avx512_active, mkl_runs_avx512

log = logging.getLogger(__name__)
# The periodic evaluation's keys logged as eval/<key> (for eval.networks).
_EVAL_LOGGED = tuple(k for k in (*EVAL_KEYS, *STAGED_EVAL_KEYS) if k != "episodes")


class TrainingInterrupted(Exception):
    """Raised inside the loop on SIGINT / SIGTERM; the run saves a checkpoint and stops."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@dataclass
class TrainResult:
    """What a finished (or interrupted) run reports back to the CLI."""

    run_dir: Path
    episodes: int
    final_eval: dict[str, Any] | None = None
    wandb_dir: str | None = None
    interrupted: str | None = None
    checkpoint: Path | None = None
    plots: list[Path] = field(default_factory=list)
    draw: str | None = None
    """The run's draw tag (``draw``, resolved when it started)."""


def updates_for_episode(cfg: TrainConfig, length: int) -> int:
    """U of Algorithm 1 for an episode of ``length`` steps (:meth:`OptimConfig.updates_for_episode`)."""
    return cfg.optim.updates_for_episode(length)


@dataclass
class _Counters:
    episodes: int = 0
    env_steps: int = 0
    updates: int = 0
    successes: int = 0
    next_eval: int = 0
    next_checkpoint: int = 0
    next_log: int = 0
    recent_success: collections.deque = field(default_factory=lambda: collections.deque(maxlen=100))
    recent_return: collections.deque = field(default_factory=lambda: collections.deque(maxlen=100))
    recent_length: collections.deque = field(default_factory=lambda: collections.deque(maxlen=100))
    # Last-update losses of the last 10 episodes, per metric: a window over episodes (not over
    # log calls), so that a resumed run reports the same numbers as a straight one.
    recent_losses: dict[str, collections.deque] = field(default_factory=dict)

    def state_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "updates": self.updates,
            "successes": self.successes,
            "next_eval": self.next_eval,
            "next_checkpoint": self.next_checkpoint,
            "next_log": self.next_log,
            "recent_success": list(self.recent_success),
            "recent_return": list(self.recent_return),
            "recent_length": list(self.recent_length),
            "recent_losses": {k: list(v) for k, v in self.recent_losses.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in (
            "episodes",
            "env_steps",
            "updates",
            "successes",
            "next_eval",
            "next_checkpoint",
            "next_log",
        ):
            setattr(self, name, int(state[name]))
        for name in ("recent_success", "recent_return", "recent_length"):
            getattr(self, name).extend(state[name])
        for k, v in state["recent_losses"].items():
            self.recent_losses[k] = collections.deque(v, maxlen=10)


class Trainer:
    """Builds every part of a run from its config and trains it (see the module docstring).

    Args:
        cfg: the validated configuration.
        run_dir: where ``metrics.jsonl``, ``eval.json`` and ``checkpoints/`` go.
        resolved_config: the resolved config as plain containers (stored in checkpoints).
    """

    def __init__(
        self, cfg: TrainConfig, run_dir: str | os.PathLike[str], resolved_config: dict[str, Any]
    ) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.resolved_config = resolved_config
        self.device = torch.device(cfg.device)
        if cfg.num_threads is not None:
            torch.set_num_threads(cfg.num_threads)
        seed_everything(cfg.seed)
        self.env = factory.make_env(cfg, num_envs=cfg.num_envs, training=True)
        self.env.set_seed(cfg.seed)
        self.agent = Agent.from_config(cfg, self.env)
        self.replay = factory.make_replay(cfg, self.env)
        check_replay_buffer(self.replay, f"replay._target_={cfg.replay._target_}")
        restrict = getattr(self.replay, "restrict_sample_keys", None)
        loss_keys = getattr(self.agent.loss, "in_keys", None)
        if cfg.replay.sample_loss_keys_only and restrict is not None and loss_keys is not None:
            restrict(loss_keys)
        self.collector = factory.make_collector(cfg, self.env, self.agent.exploration_policy)
        self.counters = _Counters(
            next_eval=cfg.eval.interval_episodes,
            next_checkpoint=cfg.checkpoint.interval_episodes,
        )
        self.wandb_id: str | None = None
        self._pending_signal: int | None = None
        # Wall-clock seconds, accumulated over resumes (kept out of the counters, which must be
        # identical between a straight and a resumed run).
        self.timing = {"train_s": 0.0, "update_s": 0.0}

    # ------------------------------------------------------------------ checkpoint state
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly: networks, targets, optimisers, buffer, RNGs, counters."""
        state = {
            "agent": self.agent.state_dict(),
            "counters": self.counters.state_dict(),
            "global_rng": capture_global_rng(),
            "env": self.env.get_state(),
            "collector": {
                "carrier": self.collector.pending_step(),
                "state": _tensors_only(self.collector.state_dict()),
            },
            "config": self.resolved_config,
            "versions": factory.package_versions(),
            "wandb_id": self.wandb_id,
            "timing": dict(self.timing),
            # Which kernels MKL ran (their rounding): a resumed run must run the same ones.
            "mkl_avx512": mkl_avx512_active(),
        }
        if self.cfg.checkpoint.keep_buffer:
            state["replay"] = self.replay.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Inverse of :meth:`state_dict` (the config must match the checkpoint's)."""
        self.agent.load_state_dict(state["agent"])
        self.counters.load_state_dict(state["counters"])
        self.env.set_state(state["env"])
        if "replay" in state:
            self.replay.load_state_dict(state["replay"])
        # The collector made its first step input when it was built (a reset of a fresh env);
        # a resumed run continues from the stored one instead (ResumableCollector).
        self.collector.restore_pending_step(state["collector"]["carrier"])
        restore_global_rng(state["global_rng"])
        self.wandb_id = state.get("wandb_id")
        self.timing.update(state.get("timing", {}))

    def save(self, name: str = "last.pt") -> Path:
        """Write ``checkpoints/<name>`` atomically."""
        return save_checkpoint(self.state_dict(), self.run_dir / "checkpoints" / name)

    def export_policy(self, path: str | os.PathLike[str] | None = None) -> Path:
        """Write the greedy policy alone (networks + resolved config, no buffer): ``policy.pt``.

        The networks are those of ``eval.networks`` (by default the target networks), stored as
        the policy's actor and Q-network, so a user loading it acts as the evaluation did.

        Small enough to commit; ``python -m hermpdqn.evaluate checkpoint=policy.pt`` reads it.
        """
        payload = {
            "policy": self.agent.policy_state_dict(self.cfg.eval.networks),
            "networks": self.cfg.eval.networks,
            "config": self.resolved_config,
            "versions": factory.package_versions(),
            "counters": self.counters.state_dict(),
        }
        return save_checkpoint(payload, self.run_dir / "policy.pt" if path is None else path)

    # ------------------------------------------------------------------ evaluation
    def evaluate(
        self,
        episodes: int,
        *,
        trajectories: int = 0,
        networks: str | None = None,
        show_progress: bool = False,
    ) -> dict[str, Any]:
        """Greedy evaluation on the fixed evaluation seed (paper protocol when episodes = 1000),
        acting with ``networks`` (online, target or average; default ``eval.networks``);
        ``show_progress``: report its progress as training does (``progress``)."""
        networks = networks or self.cfg.eval.networks
        progress = None
        if show_progress and self.cfg.progress is not False:
            progress = EvaluationProgress(
                episodes, label=f"{self._label} final evaluation ({networks} networks)",
                show=self.cfg.progress,
            )  # fmt: skip

        def on_round(done: int) -> None:
            if progress is not None:
                progress(done)
            # The final evaluation (show_progress) stops at a signal too, between two rounds of
            # episodes; the checkpoint written before it lets a resumed run evaluate again. A
            # periodic evaluation is short and the training loop stops right after it.
            if show_progress:
                self.stop_if_signalled()

        try:
            return evaluate_policy(
                self.agent.greedy_policy(networks),
                lambda n: factory.make_env(self.cfg, num_envs=n, training=False),
                episodes=episodes,
                seed=self.cfg.eval.seed,
                num_envs=self.cfg.eval.num_envs,
                return_trajectories=trajectories,
                on_round=on_round,
            )
        finally:
            if progress is not None:
                progress.close()

    @property
    def _label(self) -> str:
        return f"{self.cfg.algo} {self.cfg.env.preset} s{self.cfg.seed}"

    # ------------------------------------------------------------------ training
    def _signal(self, signum: int, frame: Any) -> None:
        self._pending_signal = signum

    def stop_if_signalled(self) -> None:
        """Raise :class:`TrainingInterrupted` if SIGINT or SIGTERM came since the handlers were
        installed: called between the phases after training (export, evaluation, plots), so a
        signal during any of them ends the run within that phase's time."""
        if self._pending_signal is not None:
            raise TrainingInterrupted(self._pending_signal)

    def _minibatches(self, num_updates: int) -> Sequence[TensorDictBase]:
        """The minibatches of one episode's ``num_updates`` gradient steps (Algorithm 1's U).

        Drawn in one call where the buffer offers ``sample_minibatches`` (same distribution as
        one ``sample`` per step, since nothing is stored between the U steps; see
        :meth:`HindsightReplayBuffer.sample_minibatches`), else one ``sample`` per step.
        """
        if num_updates <= 0:
            return ()
        batch_size = self.cfg.optim.batch_size
        draw = getattr(self.replay, "sample_minibatches", None)
        if draw is None:
            return tuple(self.replay.sample(batch_size) for _ in range(num_updates))
        return draw(batch_size, num_updates)

    def train(self, logger: RunLogger) -> None:
        """Train until ``cfg.episodes`` episodes are complete; raise TrainingInterrupted on a signal."""
        cfg, c = self.cfg, self.counters
        if c.episodes >= cfg.episodes:
            return
        progress = TrainingProgress(
            cfg.episodes,
            initial=c.episodes,
            label=self._label,
            interval=cfg.log_interval_episodes,
            show=cfg.progress,
        )
        last_eval: float | None = None
        t_start, steps_start, updates_start, t_update = (
            time.perf_counter(),
            c.env_steps,
            c.updates,
            0.0,
        )
        t_mark, update_mark = t_start, 0.0
        updated = False  # whether this process has run an update yet
        try:
            for batch in self.collector:
                now = time.perf_counter()
                self.timing["train_s"] += now - t_mark
                self.timing["update_s"] += t_update - update_mark
                t_mark, update_mark = now, t_update
                c.env_steps += batch.numel()
                finished = self.replay.extend_trajectories(batch)
                for length, ret, success in zip(
                    finished.lengths.tolist(),
                    finished.returns.tolist(),
                    finished.successes.tolist(),
                    strict=True,
                ):
                    if c.episodes >= cfg.episodes:
                        # Several envs may finish in the same step: episodes past the budget are
                        # stored but neither counted nor trained on, so a run does exactly
                        # cfg.episodes episodes' worth of updates.
                        break
                    c.episodes += 1
                    c.successes += int(success)
                    c.recent_success.append(float(success))
                    c.recent_return.append(float(ret))
                    c.recent_length.append(int(length))
                    if len(self.replay) >= max(cfg.optim.learning_starts, cfg.optim.batch_size):
                        t0 = time.perf_counter()
                        minibatches = self._minibatches(updates_for_episode(cfg, int(length)))
                        metrics = self.agent.update_many(minibatches)
                        if not updated:
                            # Everything built so far lives as long as the run: the networks,
                            # env and buffer, and the compiled graph this first call built or
                            # loaded.
                            freeze_new_objects()
                            updated = True
                        c.updates += len(minibatches)
                        t_update += time.perf_counter() - t0
                        # The last update's losses stand for the episode's (no host sync per step).
                        for k, v in ({} if metrics is None else metrics).items():
                            c.recent_losses.setdefault(k, collections.deque(maxlen=10)).append(
                                float(v)
                            )
                    self.agent.set_episode(c.episodes)
                if finished.num_episodes == 0:
                    continue
                progress.update(
                    c.episodes,
                    c.recent_success,
                    env_steps_per_s=(c.env_steps - steps_start)
                    / max(time.perf_counter() - t_start, 1e-9),
                    last_eval=last_eval,
                )
                if c.episodes >= c.next_log or c.episodes >= cfg.episodes:
                    elapsed = time.perf_counter() - t_start
                    record = self._train_metrics()
                    record["perf/env_steps_per_s"] = (c.env_steps - steps_start) / max(
                        elapsed, 1e-9
                    )
                    record["perf/updates_per_s"] = (c.updates - updates_start) / max(t_update, 1e-9)
                    record["perf/update_time_fraction"] = t_update / max(elapsed, 1e-9)
                    record["perf/rss_mib"] = rss_bytes() / 2**20
                    logger.log(record, step=c.episodes)
                    c.next_log = c.episodes + cfg.log_interval_episodes
                if cfg.eval.interval_episodes and c.episodes >= c.next_eval:
                    evaluated = self._periodic_eval()
                    last_eval = evaluated["eval/success_rate"]
                    logger.log(evaluated, step=c.episodes)
                    c.next_eval = (
                        c.episodes // cfg.eval.interval_episodes + 1
                    ) * cfg.eval.interval_episodes
                if cfg.checkpoint.interval_episodes and c.episodes >= c.next_checkpoint:
                    c.next_checkpoint = (
                        c.episodes // cfg.checkpoint.interval_episodes + 1
                    ) * cfg.checkpoint.interval_episodes
                    self.save()
                if c.episodes >= cfg.episodes:
                    break
                self.stop_if_signalled()
        finally:
            progress.close()

    def _periodic_eval(self) -> dict[str, float]:
        """``eval/*`` of ``eval.networks``, plus the success rate of both kinds of networks."""
        chosen = self.cfg.eval.networks
        record: dict[str, float] = {}
        others = [n for n in self.agent.available_networks if n != chosen]
        for networks in (chosen, *others):
            ev = self.evaluate(self.cfg.eval.episodes, networks=networks)
            record[f"eval/success_rate_{networks}"] = ev["success_rate"]
            if networks == chosen:
                record.update({f"eval/{k}": ev[k] for k in _EVAL_LOGGED if k in ev})
                for stage, share in ev.get(STAGE_BREAKDOWN_KEY, {}).items():
                    record[f"eval/failed_in_stage_{stage}"] = share
        return record

    def final_evaluation(self, episodes: int, *, trajectories: int = 0) -> dict[str, Any]:
        """The final protocol: ``episodes`` greedy episodes with ``eval.networks`` (top-level
        keys, the eval.json of the paper's protocol) and with the other networks too, both under
        ``by_networks``."""
        chosen = self.cfg.eval.networks
        result = self.evaluate(
            episodes, trajectories=trajectories, networks=chosen, show_progress=True
        )
        by_networks = {chosen: {k: v for k, v in result.items() if k != "trajectories"}}
        for networks in self.agent.available_networks:
            if networks != chosen:
                by_networks[networks] = self.evaluate(
                    episodes, networks=networks, show_progress=True
                )
        return {**result, "networks": chosen, "by_networks": by_networks}

    def _train_metrics(self) -> dict[str, Any]:
        c = self.counters
        s = list(c.recent_success)
        record: dict[str, Any] = {
            "train/success_rate_10": sum(s[-10:]) / max(len(s[-10:]), 1),
            "train/success_rate_100": sum(s) / max(len(s), 1),
            "train/return_100": sum(c.recent_return) / max(len(c.recent_return), 1),
            "train/length_100": sum(c.recent_length) / max(len(c.recent_length), 1),
            "train/success_rate_total": c.successes / max(c.episodes, 1),
            "train/epsilon": self.agent.epsilon,
            "train/lr_qvalue": self.agent.learning_rates["qvalue"],
            "train/lr_actor": self.agent.learning_rates["actor"],
            "counters/env_steps": c.env_steps,
            "counters/updates": c.updates,
            "counters/replay_size": len(self.replay),
        }
        for k, v in c.recent_losses.items():
            record[f"losses/{k}"] = sum(v) / len(v)
        return record


def _tensors_only(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _tensors_only(v) for k, v in obj.items()}
    if isinstance(obj, torch.Tensor | int | float | str | bool) or obj is None:
        return obj
    if isinstance(obj, list | tuple):
        return [_tensors_only(v) for v in obj]
    return None


_INVOCATION_KEYS = ("resume", "overwrite")
"""Keys about this invocation, never the checkpoint's: taken from the current config always."""


def _merge_for_resume(
    current: DictConfig, stored: dict[str, Any], overrides: list[str]
) -> DictConfig:
    """The stored config, with the keys of RESUME_OVERRIDABLE that the command line
    (``overrides``) sets taken from it. A key it leaves alone keeps the checkpoint's value, not
    the one today's defaults would give it: a default that changed since the run started (its
    evaluation networks, say) must not change how it continues."""
    merged = OmegaConf.merge(current, stored)
    for key in (*_INVOCATION_KEYS, *override_keys(overrides)):
        if key.split(".")[0] in RESUME_OVERRIDABLE:
            OmegaConf.update(merged, key, OmegaConf.select(current, key), merge=False)
    return merged


def run_training(
    cfg: DictConfig,
    run_dir: str | os.PathLike[str],
    sweep_dir: str | None = None,
    overrides: list[str] | None = None,
) -> TrainResult:
    """Validate ``cfg``, build a run (or resume one), train, evaluate and record it.

    ``overrides``: the command line's overrides (Hydra's ``hydra.overrides.task``); a resumed run
    refuses those that would change what the checkpoint trains (:mod:`hermpdqn.app.run_dir`).
    The run holds the run directory's lock from before anything is written to its end.
    """
    validate(cfg)  # every range check, before anything is built
    rss_at_start = rss_bytes()
    run_dir = Path(run_dir)
    # The long-lived heap stays out of the garbage collector's scans for the run
    # (hermpdqn.app.heap); the training loop adds the run's own objects after its first update.
    with RunDirLock(run_dir), frozen_heap():
        remove_stale_temp_files(run_dir)
        return _run_training(cfg, run_dir, sweep_dir, overrides or [], rss_at_start)


def _run_training(
    cfg: DictConfig, run_dir: Path, sweep_dir: str | None, overrides: list[str], rss_at_start: int
) -> TrainResult:
    checkpoint: Path | None = None
    if cfg.resume:
        checkpoint = resolve_checkpoint(cfg.resume)
    elif (run_dir / "checkpoints" / "last.pt").is_file():
        checkpoint = run_dir / "checkpoints" / "last.pt"  # re-running into the same run directory
    payload = None
    if checkpoint is not None:
        payload = load_checkpoint(checkpoint)
        missing = [
            k for k in ("agent", "counters", "config", "env", "collector") if k not in payload
        ]
        if "policy" in payload and "agent" not in payload:
            raise CheckpointError(
                f"{str(checkpoint)!r} is a policy file (networks only): it holds no optimisers, "
                "replay buffer or counters to resume from; resume from a run directory or its "
                "checkpoints/last.pt, or evaluate it with python -m hermpdqn.evaluate"
            )
        if missing:
            raise CheckpointError(
                f"checkpoint {str(checkpoint)!r} lacks {', '.join(missing)}: it is not a complete "
                "training checkpoint"
            )
        check_resume_overrides(overrides, cfg, payload["config"])
        stored = payload.get("mkl_avx512")  # absent from checkpoints of older versions
        if stored is not None and bool(stored) != mkl_avx512_active():
            kernels = {True: "MKL's AVX-512 kernels", False: "the kernels MKL picks by itself"}
            raise CheckpointError(
                f"checkpoint {str(checkpoint)!r} trained with {kernels[bool(stored)]}, and this "
                f"process runs {kernels[mkl_avx512_active()]}: resume it with "
                f"mkl_avx512={str(bool(stored)).lower()} (python -m hermpdqn.train), so that it "
                "continues exactly"
            )
        cfg = _merge_for_resume(cfg, payload["config"], overrides)
        episode = int(payload["counters"]["episodes"])
        log.info("resuming from %s at episode %d", checkpoint, episode)
        if truncate_metrics(run_dir, episode):
            log.info("metrics.jsonl cut back to episode %d (the checkpoint's)", episode)
    else:
        check_fresh_run_dir(run_dir, overwrite=bool(cfg.overwrite))
    if cfg.draw is None:
        # Fixed here, so the checkpoint's config carries it: a resumed run keeps its draw.
        cfg.draw = factory.code_commit()
    schema = validate(cfg)
    if schema.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            "invalid config value device='cuda': no CUDA device is available here; use device=cpu"
        )
    factory.check_classes(schema)
    check_run_fits(schema, run_dir)  # sizes against this machine's memory and disk
    if schema.logger.backend == "wandb" and resolve_wandb_mode(schema.logger.mode) == "online":
        check_wandb_online()  # before anything is built: one line, no long wait
    resolved = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(resolved, dict)
    trainer = Trainer(schema, run_dir, resolved)
    if payload is not None:
        try:
            trainer.load_state_dict(payload)
        except (KeyError, RuntimeError, ValueError) as err:
            raise CheckpointError(
                f"checkpoint {str(checkpoint)!r} does not fit its own configuration (networks "
                f"of another shape, or state missing): {str(err).splitlines()[0][:200]}"
            ) from None
    log.info(
        "update: %s, %s products (float32 ones through %s%s), %d UAVs side by side, "
        "%d torch thread(s)%s",
        trainer.agent.updater.update_path,
        trainer.agent.updater.matmul_precision,
        trainer.agent.updater.matmul_library,
        ", MKL's AVX-512 kernels" if mkl_runs_avx512() else "",
        schema.num_envs,
        torch.get_num_threads(),
        "".join(f", {var}={value}" for var, value in isa_caps()),
    )
    run_dir.mkdir(parents=True, exist_ok=True)
    if payload is None:
        # A checkpoint before the first record: from here on, however the process ends, the
        # run directory resumes (re-running the command continues it) instead of holding
        # records without a checkpoint, which a fresh run would refuse to append to.
        trainer.save()
    identity = run_identity(schema, run_dir, sweep_dir)
    logger = RunLogger(
        run_dir,
        backend=schema.logger.backend,
        mode=schema.logger.mode,
        project=schema.logger.project,
        group=identity["group"],
        name=identity["name"],
        tags=identity["tags"],
        config=resolved,
        resume_id=trainer.wandb_id,
    )
    trainer.wandb_id = logger.wandb_id
    result = TrainResult(
        run_dir=run_dir,
        episodes=trainer.counters.episodes,
        wandb_dir=logger.wandb_dir,
        draw=schema.draw,
    )
    previous = {s: signal.signal(s, trainer._signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        trainer.train(logger)
        result.checkpoint = trainer.save()
        trainer.export_policy()
        trainer.stop_if_signalled()
        if schema.eval_episodes > 0:
            t_eval = time.perf_counter()
            final = trainer.final_evaluation(schema.eval_episodes, trajectories=4)
            trainer.timing["final_eval_s"] = time.perf_counter() - t_eval
            result.plots = _draw_run_plots(run_dir, final.pop("trajectories"), schema)
            trainer.stop_if_signalled()
            logged = {f"final/{k}": v for k, v in final.items() if isinstance(v, int | float)}
            for networks, ev in final["by_networks"].items():
                logged[f"final/success_rate_{networks}"] = ev["success_rate"]
            logger.log(logged, step=trainer.counters.episodes)
            logger.summarize(
                {
                    "final/success_rate": final["success_rate"],
                    "final/mean_reward": final["mean_reward"],
                    "final/networks": final["networks"],
                }
            )
            write_json_atomic(run_dir / "eval.json", final)
            result.final_eval = final
        write_json_atomic(
            run_dir / "run.json",
            {
                "algo": schema.algo,
                "env": schema.env.preset,
                "seed": schema.seed,
                "episodes": trainer.counters.episodes,
                "env_steps": trainer.counters.env_steps,
                "updates": trainer.counters.updates,
                "experiment": schema.experiment.name,
                "draw": schema.draw,
                "code_commit": factory.code_commit(),
                "num_envs": schema.num_envs,
                # What the update ran (auto choices resolved on this machine).
                "update_path": trainer.agent.updater.update_path,
                "update_graphs": trainer.agent.updater.update_graphs,
                "matmul_precision": trainer.agent.updater.matmul_precision,
                "matmul_library": trainer.agent.updater.matmul_library,
                "mkl_avx512": mkl_avx512_active(),
                # The environment's caps on the libraries' instruction sets, which the run's
                # kernels followed: a benchmark record of this run names them.
                "isa_caps": dict(isa_caps()),
                **{f"wall_{k}": round(v, 3) for k, v in trainer.timing.items()},
                # The one-off compile of the update in this process (inside wall_update_s):
                # short with a warm inductor cache, much longer cold.
                "wall_compile_s": _rounded(getattr(trainer.agent.updater, "compile_seconds", None)),
                # Resident memory of this process when the run started (in a sweep's worker,
                # what earlier jobs left) and at its peak (the process's whole life).
                "rss_at_start_mib": round(rss_at_start / 2**20, 1),
                "peak_rss_mib": round(peak_rss_bytes() / 2**20, 1),
                "versions": factory.package_versions(),
            },
        )
    except TrainingInterrupted as stop:
        result.checkpoint = trainer.save()
        result.interrupted = stop.args[0]
        log.warning(
            "%s received at episode %d: checkpoint written to %s; resume with "
            "`python -m hermpdqn.train resume=%s` (plus the same overrides)",
            stop.args[0],
            trainer.counters.episodes,
            result.checkpoint,
            run_dir,
        )
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        logger.close()
    result.episodes = trainer.counters.episodes
    return result


def run_identity(
    cfg: TrainConfig, run_dir: str | os.PathLike[str], sweep_dir: str | None = None
) -> dict[str, Any]:
    """W&B group, run name and tags of a run (``logger.group`` / ``logger.name`` win).

    The group names the configuration and is unique per sweep: ``[experiment-]algo-task-<sweep
    folder>`` (the experiment named unless it is ``default``), so the seeds of one sweep share a
    group and two sweeps never do; a single run's group ends in its own run folder instead.
    """
    prefix = f"{cfg.algo}-{cfg.env.preset}"
    if cfg.experiment.name != "default":
        prefix = f"{cfg.experiment.name}-{prefix}"
    where = Path(sweep_dir).name if sweep_dir else Path(run_dir).name
    return {
        "group": cfg.logger.group or f"{prefix}-{where}",
        "name": cfg.logger.name or f"{cfg.algo}-{cfg.env.preset}-seed{cfg.seed}",
        "tags": [
            f"algo:{cfg.algo}",
            f"task:{cfg.env.preset}",
            f"experiment:{cfg.experiment.name}",
            *([f"draw:{cfg.draw}"] if cfg.draw else []),
        ],
    }


def _draw_run_plots(run_dir: Path, episodes: list[Any], cfg: TrainConfig) -> list[Path]:
    """``trajectories.png`` (first evaluation episodes, paper Fig. 7) and ``training_curve.png``."""
    from hermpdqn.plotting import plot_episode_grid, plot_training_curve

    title = f"{cfg.algo} on {cfg.env.preset}, seed {cfg.seed}"
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [
        plot_episode_grid(run_dir / "trajectories.png", episodes, title=title + ": greedy flights"),
        plot_training_curve(run_dir / "training_curve.png", records, title=title),
    ]


def _rounded(x: float | None) -> float | None:
    return None if x is None else round(x, 3)


__all__ = [
    "CheckpointError",
    "TrainResult",
    "Trainer",
    "TrainingInterrupted",
    "run_identity",
    "run_training",
    "updates_for_episode",
]
