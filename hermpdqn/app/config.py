"""Structured configuration of a training run (Hydra dataclass schemas).

The schema is registered in Hydra's ConfigStore as ``train_schema`` and used as the first entry
of ``conf/config.yaml``'s defaults list, so Hydra rejects misspelt keys and wrongly typed values
(with the key's full name) while composing, before anything is built. Range checks that a type
cannot express (a negative learning rate, batch size 0, capacity below the batch size, ε outside
[0, 1], ...) live in ``__post_init__`` and run in :func:`validate`, which the training app calls
right after composition; each raises :class:`ConfigError` naming the key and what is allowed.

The YAML presets under ``conf/`` fill these schemas: ``conf/env/*.yaml`` carries each task's
hyper-parameters (paper §5 and the original code), ``conf/algo/*.yaml`` what distinguishes
HER-MPDQN, HER-PDQN, MP-DQN and P-DQN.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from hermpdqn.objectives.lr_schedule import LR_SCHEDULES
from hermpdqn.objectives.mkl_dispatch import valid_mkl_avx512
from hermpdqn.objectives.precision import MATMUL_LIBRARIES, MATMUL_PRECISIONS

ENV_NAMES = ("direct", "relay", "relay_multi")
HINDSIGHT_STRATEGIES = ("future", "final", "episode", "none")
GSM_SUBGOALS = ("catch", "reach")
DELIVERY_BOOTSTRAPS = ("real", "none", "all")
ZONE_PLACEMENTS = ("path", "detour")
PARAM_BOUNDS = ("invert_gradients", "tanh")
LOSS_FUNCTIONS = ("mse", "huber")
PARAM_NOISES = ("none", "gaussian", "ou")
LOGGER_BACKENDS = ("wandb", "none")
WANDB_MODES = ("offline", "online", "disabled")
DEVICES = ("cpu", "cuda")
EVAL_NETWORKS = ("target", "online", "average")
MAX_SEED = 2**62
"""Largest training seed: the run derives its generators' seeds by adding small offsets, and
torch and numpy take seeds below 2**63 and 2**64."""
COMPILE_MIN_UPDATES = 100_000
"""optim.compile_update=null compiles the update of runs planning at least this many gradient
steps: the relay budget (300 000) compiles, the direct one (80 000) does not, because the one-off
compile costs about what it saves on a direct run (benchmarks/RESULTS.md, run_speed)."""


class ConfigError(ValueError):
    """A configuration value is out of its allowed range; the message names the key."""


def _one_of(choices: tuple[str, ...]) -> str:
    return f"allowed values are {', '.join(choices)}"


_NAME = "must be a non-empty name of letters, digits and _ . - (it names run folders and groups)"
_NAME_RE = r"[A-Za-z0-9_.\-]+"
_CLASS = "must name an importable class (checked when the run is built)"

ALLOWED: dict[str, str] = {
    # Top level.
    "algo": _NAME,
    "seed": f"must be an integer from 0 to {MAX_SEED} (2**62)",
    "episodes": "must be a positive integer (its metrics must fit the disk: checked at start)",
    "eval_episodes": "must be >= 0",
    "num_envs": "must be a positive integer (its envs must fit in memory: checked at start)",
    "steps_per_batch": "must be a positive integer",
    "device": _one_of(DEVICES),
    "resume": "must be null, or a checkpoint file or a run directory (checked at start)",
    "progress": "must be null, true or false",
    "overwrite": "must be true or false",
    "num_threads": "must be a positive integer or null",
    "saved_graphs": "must be true or false",
    "mkl_avx512": "must be auto, true or false",
    "draw": "must be null or " + _NAME,
    "log_interval_episodes": "must be a positive integer",
    # env
    "env.name": _one_of(ENV_NAMES),
    "env.preset": _NAME,
    "env.max_steps": "must be a positive integer",
    "env.eval_max_steps": "must be a positive integer",
    "env.out_of_bounds_terminates": "must be true or false",
    "env.negative_acceleration": "must be true or false",
    "env.catch_far_hovers": "must be true or false",
    "env.goal_switching": "must be true or false",
    "env.pairs": "must be an integer in 1..4 (supply-target pairs of relay_multi), and other than 2 only with env=relay_multi",
    "env.obstacles": "must be an integer in 0..8 (no-fly zones)",
    # agent
    "agent.qnet": "must be a mapping whose _target_ " + _CLASS.removeprefix("must "),
    "agent.actor": "must be a mapping whose _target_ " + _CLASS.removeprefix("must "),
    "agent.hidden_sizes": "must be a non-empty list of positive layer sizes",
    "agent.param_bounds": _one_of(PARAM_BOUNDS),
    "agent.layer_norm": "must be true or false",
    "agent.zone_features": "must be true or false, and true only with no-fly zones (env.obstacles > 0: env=direct_obstacles or env=relay_obstacles)",
    # loss
    "loss._target_": _CLASS,
    "loss.gamma": "must be in [0, 1)",
    "loss.loss_function": _one_of(LOSS_FUNCTIONS),
    "loss.clamp_target": "must be true or false",
    "loss.absorbing_failure": "must be true or false",
    # optim
    "optim.lr_qvalue": "must be a positive number",
    "optim.lr_actor": "must be a positive number",
    "optim.max_grad_norm": "must be a positive number, or 0 for no clipping",
    "optim.tau": "must be in (0, 1]",
    "optim.batch_size": "must be a positive integer",
    "optim.updates_per_episode": "must be >= 0",
    "optim.updates_from_length": "must be true or false",
    "optim.updates_multiplier": "must be a positive integer (1: the paper's U)",
    "optim.learning_starts": "must be >= 0",
    "optim.lr_schedule": _one_of(LR_SCHEDULES),
    "optim.lr_final_fraction": "must be in [0, 1]",
    "optim.compile_update": "must be null, true or false",
    "optim.matmul_precision": _one_of(MATMUL_PRECISIONS),
    "optim.matmul_library": _one_of(MATMUL_LIBRARIES),
    "optim.steps_per_call": "must be a positive integer",
    # replay
    "replay._target_": _CLASS,
    "replay.capacity": "must be a positive integer, at least optim.batch_size (and fit in "
    "memory: checked at start)",
    "replay.strategy": _one_of(HINDSIGHT_STRATEGIES),
    "replay.k": "must be >= 0",
    "replay.gsm_subgoal": _one_of(GSM_SUBGOALS),
    "replay.failures_under_every_goal": "must be true or false",
    "replay.hindsight_zones_placement": _one_of(ZONE_PLACEMENTS) + ", and detour only with a "
    "hindsight strategy (replay.strategy other than none)",
    "replay.delivery_bootstrap": _one_of(DELIVERY_BOOTSTRAPS)
    + ", and other than real only with env=relay_multi",
    "replay.hindsight_zones": "must be in [0, 1], and above 0 only with no-fly zones "
    "(env.obstacles > 0: env=direct_obstacles or env=relay_obstacles)",
    "replay.sample_loss_keys_only": "must be true or false",
    # exploration
    "exploration.eps_initial": "must be in [0, 1]",
    "exploration.eps_final": "must be in [0, 1]",
    "exploration.eps_decay_episodes": "must be >= 1",
    "exploration.param_noise": _one_of(PARAM_NOISES),
    "exploration.noise_sigma": "must be >= 0",
    # eval
    "eval.interval_episodes": "must be >= 0",
    "eval.episodes": "must be a positive integer",
    "eval.seed": f"must be an integer from 0 to {MAX_SEED} (2**62)",
    "eval.num_envs": "must be a positive integer (its rollouts must fit in memory: checked at "
    "start)",
    "eval.networks": _one_of(EVAL_NETWORKS),
    "eval.average_tau": "must be in (0, 1]",
    # logger
    "logger.backend": _one_of(LOGGER_BACKENDS),
    "logger.mode": "must be null or one of " + ", ".join(WANDB_MODES),
    "logger.project": _NAME,
    "logger.group": "must be null or any text",
    "logger.name": "must be null or any text",
    # experiment
    "experiment.name": _NAME,
    "experiment.label": "may be any text",
    "experiment.compare_to": "must be null or an experiment's name",
    "experiment.plan": "must be a list of <algo>@<env preset>",
    # checkpoint
    "checkpoint.interval_episodes": "must be >= 0",
    "checkpoint.keep_buffer": "must be true or false",
}
"""What each key of the schema allows: the single source of the range checks' messages and of
``--help`` (a test walks the schema and requires an entry for every field). Where only the
type constrains a key, Hydra checks it while composing; sizes are also checked against the
machine when the run starts (hermpdqn.app.resources)."""


def _check(cond: bool, key: str, value: Any, detail: str = "") -> None:
    if not cond:
        raise ConfigError(f"invalid config value {key}={value!r}: {ALLOWED[key]}{detail}")


def _check_choice(key: str, value: Any, choices: tuple[str, ...]) -> None:
    _check(value in choices, key, value)


def _check_name(key: str, value: Any) -> None:
    import re

    _check(isinstance(value, str) and re.fullmatch(_NAME_RE, value) is not None, key, value)


def _check_seed(key: str, value: Any) -> None:
    _check(
        isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= MAX_SEED,
        key,
        value,
    )


@dataclass
class EnvConfig:
    """The navigation task (paper §3 and §5) and the options where paper and code disagree."""

    name: str = "direct"
    """Which task: direct, relay or relay_multi (K supply-target pairs in order)."""
    preset: str = "direct"
    """Name of the conf/env preset (direct, relay, relay_multi, direct_obstacles, relay_obstacles, direct_original, relay_original); names runs."""
    max_steps: int = 100
    """Training horizon in steps (paper: 100)."""
    eval_max_steps: int = 100
    """Horizon of the greedy evaluation (paper text: 100; the published numbers used 200)."""
    out_of_bounds_terminates: bool = True
    """End the episode when the UAV leaves the [-1, 1]² arena (paper; the original relay code has no boundary)."""
    negative_acceleration: bool = True
    """MOVE's parameter c ∈ [-1, 1] accelerates by 0.5·c (paper); False clips c to [0, 1] as the original direct code."""
    catch_far_hovers: bool = False
    """Relay: a CATCH far from the supply hovers (original code) instead of advancing one step (paper)."""
    goal_switching: bool = True
    """Relay: the goal-switching mechanism (paper §4.2); set per algorithm by conf/algo."""
    pairs: int = 2
    """relay_multi: K, the supply-target pairs done in order (1..4); the presets' horizon is 100·K."""
    obstacles: int = 0
    """M circular no-fly zones drawn per episode; entering one ends it as a failure (0: the paper's tasks)."""


@dataclass
class AgentConfig:
    """The networks: goal features, actor-parameter network π_θx, Q-network Q_θQ (paper Fig. 4)."""

    qnet: dict[str, Any] = field(
        default_factory=lambda: {"_target_": "hermpdqn.modules.MultiPassQNet"}
    )
    """Q-network class by ``_target_`` (MultiPassQNet for MP-DQN, SinglePassQNet for P-DQN, or your own)."""
    actor: dict[str, Any] = field(
        default_factory=lambda: {"_target_": "hermpdqn.modules.ActorParamNet"}
    )
    """Actor-parameter network class by ``_target_``."""
    hidden_sizes: list[int] = field(default_factory=lambda: [128, 64])
    """Hidden layer sizes of both networks (paper: (128, 64) direct, (256, 128, 64) relay)."""
    param_bounds: str = "invert_gradients"
    """How the actor keeps parameters in [-1, 1]: invert_gradients (original) or tanh."""
    layer_norm: bool = False
    """LayerNorm (no learned scale or shift) before each hidden activation of the Q-network, beyond the paper; keeps the fused update."""
    zone_features: bool = False
    """Goal features add, per no-fly zone, how it lies across the straight path to the goal and across the UAV's heading (zone_path_features); needs an env with obstacles."""

    def __post_init__(self) -> None:
        _check(
            len(self.hidden_sizes) > 0 and all(h > 0 for h in self.hidden_sizes),
            "agent.hidden_sizes",
            self.hidden_sizes,
        )
        _check_choice("agent.param_bounds", self.param_bounds, PARAM_BOUNDS)


@dataclass
class LossConfig:
    """The P-DQN-family loss (paper eqs. 13-15), chosen by ``_target_``."""

    _target_: str = "hermpdqn.objectives.PDQNLoss"
    gamma: float = 0.99
    """Discount factor γ."""
    loss_function: str = "mse"
    """Q regression loss: mse (paper eq. 13) or huber."""
    clamp_target: bool = True
    """Clamp the TD target to [-1/(1-γ), 0], the range of returns under the sparse reward."""
    absorbing_failure: bool = True
    """Bootstrap a terminal step that is not a success (leaving the arena) from -1/(1-γ), the
    value of never reaching the goal. False: from 0, eq. 14 read literally; under the sparse
    reward that makes leaving the arena early look better than trying for the goal, and the
    agent learns to leave (docs/failed_terminals.md)."""

    def __post_init__(self) -> None:
        _check(0.0 <= self.gamma < 1.0, "loss.gamma", self.gamma)
        _check_choice("loss.loss_function", self.loss_function, LOSS_FUNCTIONS)


@dataclass
class OptimConfig:
    """Optimisers and the update schedule (Algorithm 1)."""

    lr_qvalue: float = 1e-2
    """Adam learning rate of the Q-network α_θQ."""
    lr_actor: float = 1e-3
    """Adam learning rate of the actor-parameter network α_θx."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip of both networks (0 disables)."""
    tau: float = 0.001
    """Soft target-update rate τ after every gradient step."""
    batch_size: int = 128
    """Minibatch size B."""
    updates_per_episode: int = 40
    """U: gradient steps after each completed episode (used when updates_from_length is false)."""
    updates_from_length: bool = False
    """Relay rule: U = floor(0.1·(T - 1)) + 1 for an episode of T steps."""
    updates_multiplier: int = 1
    """Beyond the paper: m·U gradient steps after each episode instead of U (1: the paper's U).
    A higher update-to-data ratio for a task whose budget of episodes is fixed; an integer, so
    that m = 1 is exactly the paper's schedule and each episode's steps stay a whole number."""
    learning_starts: int = 128
    """Stored transitions before the first update."""
    lr_schedule: str = "constant"
    """Learning rates over the training episodes: constant (paper), linear or cosine annealing of
    both from their base values down to lr_final_fraction of them at the last episode
    (hermpdqn.objectives.lr_schedule)."""
    lr_final_fraction: float = 0.1
    """Factor of the base learning rates at the last episode (linear / cosine only)."""
    compile_update: bool | None = None
    """torch.compile the fused update step (faster per step, after a one-off compile that a warm
    inductor cache makes short): true, false, or null (auto): on when the run plans at least
    COMPILE_MIN_UPDATES gradient steps. The default experiment sets true. Falls back to the
    eager step if compilation fails. Same maths, different float rounding: a compiled run does
    not reproduce an eager run's numbers."""
    matmul_precision: str = "auto"
    """Precision of the fused update's large matrix products: auto (default), float32, bfloat16
    or bfloat16_backward. bfloat16: products of at least 3·2^20 multiply-adds (the relay
    network's hidden layers; hermpdqn.objectives._fused.LARGE_PRODUCT_MACS) take bfloat16 inputs and
    outputs, accumulated in float32; weights, gradients, losses and Adam stay float32. It
    changes the numerics (about 3 significant digits per product). bfloat16_backward: only the
    backward pass's large products, the forward passes float32 (closer to float32, a little
    slower than bfloat16). auto: bfloat16_backward on a CPU with fast bfloat16 instructions (AMX
    or AVX-512 BF16) for networks with large products, float32 everywhere else (an AVX2-only CPU
    runs bfloat16 products several times slower; hermpdqn.objectives.precision). The run
    records its choice in run.json (matmul_precision)."""
    matmul_library: str = "auto"
    """Which library computes the fused update's large float32 products (those of at least
    3·2^20 multiply-adds that matmul_precision leaves float32): auto (default), blas (torch's
    BLAS, MKL in the pip wheels) or onednn. auto: onednn on an AMD CPU with AVX-512 (where MKL
    runs its AVX2 kernels) for networks with large products (the relay networks), blas
    everywhere else (hermpdqn.objectives.precision). Both are float32; their sums differ in
    order, so their numbers differ by float rounding. The run records its choice in run.json
    (matmul_library)."""
    steps_per_call: int = 1
    """With the compiled update: an episode's U gradient steps run this many at a time through
    one compiled graph (the same updates in the same order; the graph's per-call cost, dynamo's
    guards and the runtime wrappers, is paid once per call). 1 (default): one step per call.
    The multi-step graph compiles in about steps_per_call times the one-step graph's time."""

    def updates_for_episode(self, length: int) -> int:
        """U of Algorithm 1: constant (direct: 40), or ⌊0.1·(T − 1)⌋ + 1 for T steps (relay);
        times ``updates_multiplier``."""
        base = int(0.1 * (length - 1)) + 1 if self.updates_from_length else self.updates_per_episode
        return self.updates_multiplier * base

    def __post_init__(self) -> None:
        for key in ("lr_qvalue", "lr_actor"):
            value = getattr(self, key)
            _check(value > 0 and math.isfinite(value), f"optim.{key}", value)
        _check(0.0 < self.tau <= 1.0, "optim.tau", self.tau)
        _check(
            self.max_grad_norm >= 0 and math.isfinite(self.max_grad_norm),
            "optim.max_grad_norm",
            self.max_grad_norm,
        )
        _check_choice("optim.lr_schedule", self.lr_schedule, LR_SCHEDULES)
        _check_choice("optim.matmul_precision", self.matmul_precision, MATMUL_PRECISIONS)
        _check_choice("optim.matmul_library", self.matmul_library, MATMUL_LIBRARIES)
        _check(self.steps_per_call >= 1, "optim.steps_per_call", self.steps_per_call)
        _check(
            0.0 <= self.lr_final_fraction <= 1.0, "optim.lr_final_fraction", self.lr_final_fraction
        )
        _check(self.batch_size > 0, "optim.batch_size", self.batch_size)
        _check(self.updates_per_episode >= 0, "optim.updates_per_episode", self.updates_per_episode)
        _check(self.updates_multiplier >= 1, "optim.updates_multiplier", self.updates_multiplier)
        _check(self.learning_starts >= 0, "optim.learning_starts", self.learning_starts)


@dataclass
class ReplayConfig:
    """The hindsight replay buffer (paper §4.2-4.3), chosen by ``_target_``."""

    _target_: str = "hermpdqn.data.HindsightReplayBuffer"
    capacity: int = 50_000
    """Replay capacity R in transitions (paper: 50 000 direct, 150 000 relay)."""
    strategy: str = "future"
    """Hindsight goal strategy: future (paper), final, episode, or none (no relabelling)."""
    k: int = 4
    """Relabelled goals per real one: a sampled transition is relabelled with probability k/(k+1)."""
    gsm_subgoal: str = "catch"
    """Goal switching only: a hindsight stage-1 goal is reached by a CATCH within the catch radius
    of it (catch, default) or by any step ending within the goal radius (reach, original code)."""
    failures_under_every_goal: bool = False
    """A step that ended its episode without success (leaving the arena, entering a no-fly zone)
    stays a failure whatever goal it is relabelled with: reward -1, terminal (false: a hindsight
    goal at the failure's own end point counts as reached)."""
    delivery_bootstrap: str = "real"
    """Multi-stage relay: which deliveries that are not the last pair's bootstrap into the next
    pair's fetching value: real (real-goal ones; hindsight successes of a carrying stage are
    terminal), none (every delivery ends its stage as a terminal success) or all (hindsight
    successes of an intermediate carrying stage bootstrap too; ``hermpdqn.data.hindsight``)."""
    hindsight_zones: float = 0.0
    """Obstacle tasks: the fraction of sampled transitions trained on a counterfactual no-fly
    zone placed on the path the UAV flew afterwards (``hermpdqn.data.zones``); 0: none."""
    hindsight_zones_placement: str = "path"
    """Where the counterfactual zones go: path (on or beside a later position of the flight) or
    detour (across the straight line to a hindsight goal that the flight there went around)."""
    sample_loss_keys_only: bool = True
    """Samples carry only the keys the loss reads (its ``in_keys``) and the relabeller needs,
    not the raw physics under ``state`` (faster sampling; see
    ``HindsightReplayBuffer.restrict_sample_keys``). false: every stored key, e.g. for a custom
    loss without ``in_keys``."""

    def __post_init__(self) -> None:
        _check(self.capacity > 0, "replay.capacity", self.capacity)
        _check_choice("replay.strategy", self.strategy, HINDSIGHT_STRATEGIES)
        _check_choice("replay.gsm_subgoal", self.gsm_subgoal, GSM_SUBGOALS)
        _check(self.k >= 0, "replay.k", self.k)
        _check(0.0 <= self.hindsight_zones <= 1.0, "replay.hindsight_zones", self.hindsight_zones)
        _check_choice("replay.delivery_bootstrap", self.delivery_bootstrap, DELIVERY_BOOTSTRAPS)
        _check_choice(
            "replay.hindsight_zones_placement", self.hindsight_zones_placement, ZONE_PLACEMENTS
        )
        _check(
            self.hindsight_zones_placement != "detour" or self.strategy != "none",
            "replay.hindsight_zones_placement",
            self.hindsight_zones_placement,
            f"; replay.strategy is {self.strategy}",
        )


@dataclass
class ExplorationConfig:
    """ε-greedy with uniform random parameters, ε scheduled per episode (paper §5)."""

    eps_initial: float = 0.05
    """ε at episode 0."""
    eps_final: float = 0.05
    """ε after eps_decay_episodes episodes."""
    eps_decay_episodes: int = 1
    """Episodes of the linear decay from eps_initial to eps_final."""
    param_noise: str = "none"
    """Extra noise on the greedy parameters: none, gaussian or ou (Ornstein-Uhlenbeck)."""
    noise_sigma: float = 0.1
    """Scale of the parameter noise."""

    def __post_init__(self) -> None:
        for key in ("eps_initial", "eps_final"):
            value = getattr(self, key)
            _check(0.0 <= value <= 1.0, f"exploration.{key}", value)
        _check(
            self.eps_decay_episodes >= 1, "exploration.eps_decay_episodes", self.eps_decay_episodes
        )
        _check_choice("exploration.param_noise", self.param_noise, PARAM_NOISES)
        _check(self.noise_sigma >= 0, "exploration.noise_sigma", self.noise_sigma)


@dataclass
class EvalConfig:
    """Greedy evaluation on fixed seeds (periodic during training, and the final protocol)."""

    interval_episodes: int = 200
    """Training episodes between periodic evaluations (0 disables them)."""
    episodes: int = 100
    """Episodes of each periodic evaluation (the final one uses top-level eval_episodes)."""
    seed: int = 1_000_003
    """Seed of the evaluation environments (fixed, independent of the training seed)."""
    num_envs: int = 100
    """Evaluation episodes run side by side."""
    networks: str = "target"
    """Which weights act greedily in evaluations and in the exported policy.pt: target (default),
    the target networks, i.e. the Polyak average (τ-EMA) of the online weights the soft updates
    maintain; online, the networks being trained (what the paper's numbers presumably use); or
    average, a Polyak average at a rate of its own (eval.average_tau), kept for evaluation only,
    so it does not change training. The final evaluation scores online and target both
    (eval.json ``by_networks``); why target is the default: docs/scoring.md."""
    average_tau: float = 3e-4
    """Rate per gradient step of the evaluation-only average (eval.networks=average): it spans
    about 1/average_tau gradient steps (3e-4: ~3300 steps, 83 direct episodes)."""

    def __post_init__(self) -> None:
        _check_choice("eval.networks", self.networks, EVAL_NETWORKS)
        _check_seed("eval.seed", self.seed)
        _check(0.0 < self.average_tau <= 1.0, "eval.average_tau", self.average_tau)
        _check(self.interval_episodes >= 0, "eval.interval_episodes", self.interval_episodes)
        _check(self.episodes > 0, "eval.episodes", self.episodes)
        _check(self.num_envs > 0, "eval.num_envs", self.num_envs)


@dataclass
class LoggerConfig:
    """Where metrics go besides the run directory's metrics.jsonl (always written)."""

    backend: str = "wandb"
    """wandb or none."""
    mode: str | None = None
    """W&B mode: offline, online or disabled; null (default): WANDB_MODE from the environment
    when set, else offline (upload later with `wandb sync`)."""
    project: str = "hermpdqn"
    """W&B project."""
    group: str | None = None
    """W&B group; null: <experiment->algo-task-<sweep folder> for the runs of a sweep (one group
    per sweep and configuration), <experiment->algo-task-<run folder> for a single run (the
    experiment named unless it is the default)."""
    name: str | None = None
    """W&B run name; null: algo-task-seed<seed>."""

    def __post_init__(self) -> None:
        _check_choice("logger.backend", self.backend, LOGGER_BACKENDS)
        if self.mode is not None:
            _check_choice("logger.mode", self.mode, WANDB_MODES)
        _check_name("logger.project", self.project)


@dataclass
class ExperimentConfig:
    """Which experiment a run belongs to (conf/experiment/<name>.yaml sets these)."""

    name: str = "default"
    """The conf/experiment file (default, paper, original, or a research variant)."""
    label: str = ""
    """What the experiment is, in a few words (tables and W&B)."""
    compare_to: str | None = None
    """The experiment it is measured against (null: none)."""
    plan: list[str] = field(default_factory=list)
    """The runs benchmarks/reproduce.py makes of it, as ``<algo>@<env preset>`` (each on the
    paper's seven seeds; empty: none)."""

    def __post_init__(self) -> None:
        _check_name("experiment.name", self.name)
        if self.compare_to is not None:
            _check_name("experiment.compare_to", self.compare_to)
        cell_re = f"{_NAME_RE}@{_NAME_RE}"
        well_formed = all(re.fullmatch(cell_re, str(cell)) for cell in self.plan)
        _check(well_formed, "experiment.plan", list(self.plan))


@dataclass
class CheckpointConfig:
    """Periodic checkpoints (networks, targets, optimisers, buffer, RNG states, counters)."""

    interval_episodes: int = 500
    """Training episodes between checkpoints (0: only the final one and on interruption)."""
    keep_buffer: bool = True
    """Include the replay buffer, so that a resumed run continues exactly."""

    def __post_init__(self) -> None:
        _check(self.interval_episodes >= 0, "checkpoint.interval_episodes", self.interval_episodes)


@dataclass
class TrainConfig:
    """A whole training run. The top-level keys are the ones users override most."""

    algo: str = "hermpdqn"
    """Name of the algorithm preset (set by conf/algo; used for run names)."""
    seed: int = 0
    """Seed of everything random in training (networks, exploration, envs, replay sampling)."""
    episodes: int = 2000
    """Training budget in episodes (paper: 2000 direct, 30 000 relay)."""
    eval_episodes: int = 1000
    """Greedy episodes of the final evaluation (paper protocol: 1000)."""
    num_envs: int = 1
    """Training environments stepped side by side (1 reproduces the paper's sequential loop)."""
    steps_per_batch: int = 1
    """Steps of every environment per collector batch."""
    device: str = "cpu"
    """cpu or cuda."""
    resume: str | None = None
    """Checkpoint to resume from (a file, or a run directory holding checkpoints/last.pt)."""
    progress: bool | None = None
    """Progress display: None (default) a bar on a terminal and plain lines elsewhere; true: the
    bar; false: nothing."""
    overwrite: bool = False
    """Let a fresh run replace the records of another run left in its run directory without a
    checkpoint (otherwise refused)."""
    num_threads: int | None = None
    """torch intra-op threads of this run (None: torch's default). Parallel jobs on few cores
    want 1: two processes with torch's default threads stall each other badly."""
    mkl_avx512: Any = "auto"
    """MKL's AVX-512 kernels for float32 products on AMD CPUs, where MKL picks its AVX2 ones by
    itself (hermpdqn/objectives/mkl_dispatch.py): auto (on for an AMD CPU with AVX-512, off
    elsewhere), true or false. Set when the process starts, before torch loads; run.json
    records whether it took effect."""
    saved_graphs: bool = True
    """Save the compiled update's graphs in hermpdqn's cache folder (graphs/), and load them in
    later runs of the same code and configuration but the seed instead of tracing the update
    again (hermpdqn.objectives.graph_cache; torch's ahead-of-time compile). false: trace it in
    every run. The same update either way."""
    log_interval_episodes: int = 10
    """Training episodes between metric records (metrics.jsonl and W&B)."""
    draw: str | None = None
    """Tag of this draw of the configuration (null: the code's commit, fixed when the run
    starts). Runs of one configuration with different draws live side by side and are summarised
    apart; a resumed run keeps the draw it started with."""
    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)

    def __post_init__(self) -> None:
        _check_seed("seed", self.seed)
        _check_name("algo", self.algo)
        _check_name("env.preset", self.env.preset)
        if self.draw is not None:
            _check_name("draw", self.draw)
        _check(self.episodes > 0, "episodes", self.episodes)
        _check(self.eval_episodes >= 0, "eval_episodes", self.eval_episodes)
        _check(self.num_envs > 0, "num_envs", self.num_envs)
        _check(self.steps_per_batch > 0, "steps_per_batch", self.steps_per_batch)
        _check(self.log_interval_episodes > 0, "log_interval_episodes", self.log_interval_episodes)
        _check(self.num_threads is None or self.num_threads > 0, "num_threads", self.num_threads)
        _check(valid_mkl_avx512(self.mkl_avx512), "mkl_avx512", self.mkl_avx512)
        _check_choice("device", self.device, DEVICES)
        _check_choice("env.name", self.env.name, ENV_NAMES)
        _check(self.env.max_steps > 0, "env.max_steps", self.env.max_steps)
        _check(self.env.eval_max_steps > 0, "env.eval_max_steps", self.env.eval_max_steps)
        _check(1 <= self.env.pairs <= 4, "env.pairs", self.env.pairs)
        # Only relay_multi reads it: elsewhere a changed value (experiment=pairs3 env=direct, say)
        # would be ignored silently. The schema's default stays allowed, as stored configs hold it.
        _check(
            self.env.pairs == EnvConfig.pairs or self.env.name == "relay_multi",
            "env.pairs",
            self.env.pairs,
            f"; env.name is {self.env.name}",
        )
        _check(0 <= self.env.obstacles <= 8, "env.obstacles", self.env.obstacles)
        _check(
            not self.agent.zone_features or self.env.obstacles > 0,
            "agent.zone_features",
            self.agent.zone_features,
            f"; env.obstacles is {self.env.obstacles}",
        )
        # Only relay_multi has deliveries before the last pair's: elsewhere any other value than
        # the schema's default would be ignored silently.
        _check(
            self.replay.delivery_bootstrap == ReplayConfig.delivery_bootstrap
            or self.env.name == "relay_multi",
            "replay.delivery_bootstrap",
            self.replay.delivery_bootstrap,
            f"; env.name is {self.env.name}",
        )
        _check(
            not self.replay.hindsight_zones or self.env.obstacles > 0,
            "replay.hindsight_zones",
            self.replay.hindsight_zones,
            f"; env.obstacles is {self.env.obstacles}",
        )
        _check(
            self.replay.capacity >= self.optim.batch_size,
            "replay.capacity",
            self.replay.capacity,
            f"; optim.batch_size is {self.optim.batch_size}",
        )


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity, which a batch scheduler may narrow)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


SWEPT_KEYS_ENV = "HERMPDQN_SWEPT_KEYS"
"""Environment variable through which the launching process tells its jobs (also those in
joblib's worker processes, which inherit it) which keys the command line sweeps."""
_NAMED_IN_RUN_DIR = ("seed", "algo", "env")


def swept_suffix(task_overrides: Any) -> str:
    """The run folder's suffix naming the job's values of the swept keys other than seed, algo
    and env (which the folder names already), e.g. ``-optim.lr_qvalue=0.001``; empty when the
    sweep varies nothing else. Without it, two jobs that differ only in such a key would share a
    run folder and the second would resume the first."""
    swept = [k for k in os.environ.get(SWEPT_KEYS_ENV, "").split(",") if k]
    if not swept:
        return ""
    values = dict(str(o).split("=", 1) for o in task_overrides if "=" in str(o))
    parts = [f"{k}={values[k]}" for k in swept if k not in _NAMED_IN_RUN_DIR and k in values]
    return "-" + ",".join(parts).replace("/", "_") if parts else ""


def field_docs(module: str) -> dict[str, dict[str, str]]:
    """Per class of ``module``, the docstring under each of its fields (read from the source
    with ``ast``: attribute docstrings are not kept at run time)."""
    import ast
    import inspect
    import sys

    docs: dict[str, dict[str, str]] = {}
    for node in ast.parse(inspect.getsource(sys.modules[module])).body:
        if isinstance(node, ast.ClassDef):
            body = node.body
            docs[node.name] = {
                item.target.id: " ".join(nxt.value.value.split())
                for item, nxt in zip(body, [*body[1:], None], strict=True)
                if isinstance(item, ast.AnnAssign)
                and isinstance(item.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            }
    return docs


def schema_help(root: type | None = None, width: int = 100) -> str:
    """Every key of a schema dataclass (default: the training config, with each key's rule from
    :data:`ALLOWED`) with its default and one-line description, for ``--help``. The evaluate app
    passes its own schema, so that this module need not import it."""
    import dataclasses
    import textwrap

    schema = "train" if root is None else "other"
    root = TrainConfig if root is None else root
    docs = field_docs(root.__module__)
    lines: list[str] = []

    def walk(cls: type, prefix: str) -> None:
        for f in dataclasses.fields(cls):
            default = (
                f.default
                if f.default is not dataclasses.MISSING
                else f.default_factory()  # type: ignore[misc]
                if f.default_factory is not dataclasses.MISSING
                else None
            )
            if dataclasses.is_dataclass(default):
                walk(type(default), f"{prefix}{f.name}.")
                continue
            text = docs.get(cls.__name__, {}).get(f.name, "")
            allowed = ALLOWED.get(f"{prefix}{f.name}") if schema == "train" else None
            if allowed:
                text = f"{text} [{allowed}]".strip()
            head = f"{prefix}{f.name}={default!r}"
            lines.append(
                textwrap.fill(
                    f"{head}: {text}" if text else head,
                    width=width,
                    initial_indent="  ",
                    subsequent_indent="      ",
                )
            )

    walk(root, "")
    return "\n".join(lines)


def register_configs() -> None:
    """Register the schema in Hydra's ConfigStore and the ``hermpdqn_cores`` resolver that sizes
    the parallel launcher (idempotent)."""
    ConfigStore.instance().store(name="train_schema", node=TrainConfig)
    if not OmegaConf.has_resolver("hermpdqn_cores"):
        OmegaConf.register_new_resolver("hermpdqn_cores", available_cores)
    if not OmegaConf.has_resolver("hermpdqn_help"):
        OmegaConf.register_new_resolver("hermpdqn_help", lambda: schema_help())
    if not OmegaConf.has_resolver("hermpdqn_swept"):
        OmegaConf.register_new_resolver("hermpdqn_swept", swept_suffix)
    if not OmegaConf.has_resolver("hermpdqn_horizon"):
        # relay_multi's horizon follows env.pairs: 100 steps per pair
        OmegaConf.register_new_resolver("hermpdqn_horizon", lambda pairs: 100 * int(pairs))


def validate(cfg: DictConfig) -> TrainConfig:
    """Run every range check of the schema on a composed config; raise ConfigError on a bad value."""
    obj = OmegaConf.to_object(cfg)
    if not isinstance(obj, TrainConfig):
        raise ConfigError(
            f"the composed config is a {type(obj).__name__}, not a TrainConfig: "
            "conf/config.yaml must list train_schema first in its defaults"
        )
    return obj
