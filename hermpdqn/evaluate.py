"""``python -m hermpdqn.evaluate checkpoint=PATH [episodes=1000] [output=FILE.json] [plot=true]``.

A Hydra app like the training one (``--help`` lists every key, ``--cfg job`` prints them, a
misspelt key fails at once); it writes nothing but ``output`` and the plot.

Greedy evaluation of a trained policy with the paper's protocol (success rate eq. 18, mean
reward, mean length), on a checkpoint alone: the environment and the networks are rebuilt from
the resolved config stored in it, and it is loaded with ``weights_only=True``. ``plot=true``
draws the first episodes' flight paths like the paper's Figure 7. ``networks=online|target|average``
chooses the acting weights of a training checkpoint (default: the run's ``eval.networks``).
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

if __name__ == "__main__":  # before the imports below, which take a moment
    from hermpdqn.app.signals import exit_on_signal_until_started

    exit_on_signal_until_started()

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

# The checkpoint, evaluation and plotting modules (torch, torchrl, matplotlib) load only when an
# evaluation runs: --help, --cfg and a bad key answer without them.

log = logging.getLogger(__name__)


@dataclass
class EvaluateArgs:
    """Command-line arguments (``key=value``)."""

    checkpoint: str = "???"
    """Checkpoint or policy file (policy.pt), or a run directory (its checkpoints/last.pt)."""
    episodes: int = 1000
    """Greedy episodes (paper: 1000)."""
    output: str | None = None
    """Also write the results to this JSON file (the keys of eval.json)."""
    plot: bool = False
    """Draw the first episodes' trajectories to a PNG (paper Fig. 7)."""
    plot_file: str | None = None
    """Where the PNG goes (default: beside the output file, <output>.trajectories.png, else
    trajectories.png in the current directory; never beside the checkpoint)."""
    device: str = "cpu"
    """Where the networks run: cpu or cuda (tensors are mapped there on load, so a checkpoint
    trained on CUDA evaluates on a CPU machine)."""
    plot_episodes: int = 4
    """How many episodes to draw."""
    seed: int | None = None
    """Evaluation seed (default: the run's eval.seed)."""
    max_steps: int | None = None
    """Episode horizon (default: the run's env.eval_max_steps)."""
    num_envs: int | None = None
    """Episodes run side by side (default: the run's eval.num_envs)."""
    mkl_avx512: Any = "auto"
    """MKL's AVX-512 kernels on AMD CPUs, as the training key of that name: auto, true or false
    (a run evaluates with the products' rounding it trained with when both say the same)."""
    networks: str | None = None
    """online, target or average networks (default: the run's eval.networks). A training
    checkpoint holds online and target (and average where the run kept one); a policy file holds
    the one it was exported with."""
    progress: bool | None = None
    """Progress display: null (default) a bar on a terminal and a few plain lines elsewhere (after
    the first round, then each tenth of the episodes); true: the bar; false: nothing."""


def evaluate_checkpoint(args: EvaluateArgs) -> dict[str, Any]:
    """Rebuild env and policy from a checkpoint and evaluate it.

    Returns ``{"result": <the eval.json dict, with "networks">, "png": <the plot's path or None>}``.
    """
    from hermpdqn.api import evaluate_policy, load_policy
    from hermpdqn.app.checkpoint import resolve_checkpoint
    from hermpdqn.plotting import plot_episode_grid

    path = resolve_checkpoint(args.checkpoint)
    policy = load_policy(path, device=args.device, networks=args.networks, max_steps=args.max_steps)
    cfg = policy.config
    n_plot = args.plot_episodes if args.plot else 0
    from hermpdqn.app.progress import EvaluationProgress

    progress = EvaluationProgress(args.episodes, label="evaluate", show=args.progress)
    try:
        result = evaluate_policy(
            policy,
            episodes=args.episodes,
            seed=args.seed,
            num_envs=args.num_envs,
            trajectories=n_plot,
            on_round=progress,
        )
    finally:
        progress.close()
    result["networks"] = policy.networks
    episodes = result.pop("trajectories", [])
    if args.plot:
        if args.plot_file:
            png = Path(args.plot_file)
        elif args.output:
            png = Path(args.output).with_suffix(".trajectories.png")
        else:
            png = Path("trajectories.png")
        plot_episode_grid(png, episodes, title=f"{cfg.algo} on {cfg.env.name} (seed {cfg.seed})")
        result_png = str(png)
    else:
        result_png = None
    return {"result": result, "png": result_png}


def _check(args: EvaluateArgs) -> None:
    """Range checks the schema's types cannot express; ValueError naming the key."""
    if args.episodes <= 0:
        raise ValueError(f"episodes must be a positive integer, got {args.episodes}")
    from hermpdqn.app.config import EVAL_NETWORKS

    if args.device not in ("cpu", "cuda"):
        raise ValueError(f"device={args.device!r}: allowed values are cpu, cuda")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ValueError("device='cuda': no CUDA device is available here; use device=cpu")
    if args.networks not in (None, *EVAL_NETWORKS):
        raise ValueError(
            f"networks={args.networks!r}: allowed values are {', '.join(EVAL_NETWORKS)}"
        )
    from hermpdqn.objectives.mkl_dispatch import valid_mkl_avx512

    if not valid_mkl_avx512(args.mkl_avx512):
        raise ValueError(f"mkl_avx512={args.mkl_avx512!r}: allowed values are auto, true, false")


def run(args: EvaluateArgs) -> int:
    """Evaluate, print (and optionally write) the results; the exit status."""
    try:
        _check(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if not Path(args.checkpoint).exists():  # before torch loads: the answer is at once
        print(f"error: checkpoint {args.checkpoint!r} does not exist", file=sys.stderr)
        return 1
    from hermpdqn.objectives.mkl_dispatch import configure_mkl_avx512

    mkl_note = configure_mkl_avx512(args.mkl_avx512, device=args.device)  # before torch loads
    if mkl_note is not None:
        print(f"warning: {mkl_note}", file=sys.stderr)
    from hermpdqn.app.signals import signals_deferred

    with signals_deferred():  # torch's import runs whole; a signal then ends the run as usual
        from hermpdqn.app.checkpoint import CheckpointError
        from hermpdqn.app.evaluation import describe_evaluation

    try:
        out = evaluate_checkpoint(args)
    except CheckpointError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    result = out["result"]
    print(
        f"greedy evaluation ({result['networks']} networks) over {result['episodes']} episodes: "
        + describe_evaluation(result)
    )
    if args.output:
        dest = Path(args.output)
        dest.parent.mkdir(parents=True, exist_ok=True)
        from hermpdqn.app.run_dir import write_json_atomic

        write_json_atomic(dest, result)
        print(f"results written to {dest}")
    if out["png"]:
        print(f"trajectories drawn to {out['png']}")
    return 0


def _register() -> None:
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf as _OC

    from hermpdqn.app.config import register_configs, schema_help

    register_configs()
    ConfigStore.instance().store(name="evaluate_schema", node=EvaluateArgs)
    if not _OC.has_resolver("hermpdqn_evaluate_help"):
        _OC.register_new_resolver("hermpdqn_evaluate_help", lambda: schema_help(EvaluateArgs))


_exit_code = 0


def _hydra_main() -> None:
    import hydra

    @hydra.main(version_base="1.3", config_path="conf", config_name="evaluate")
    def app(cfg: Any) -> None:
        global _exit_code
        try:
            args = OmegaConf.to_object(cfg)
        except OmegaConfBaseException as err:  # e.g. checkpoint=??? left unset
            print(
                f"error: {str(err).splitlines()[0]} (checkpoint=PATH is required)", file=sys.stderr
            )
            _exit_code = 2
            return
        assert isinstance(args, EvaluateArgs)
        _exit_code = run(args)

    app()


if __name__ == "__main__":
    from hermpdqn.train import _Interrupted, install_signal_handlers

    install_signal_handlers()
    _register()
    try:
        _hydra_main()
    except _Interrupted as stop:
        print(f"interrupted by {stop.args[0]}", file=sys.stderr)
        sys.exit(128 + stop.signum)
    from hermpdqn.app.heap import freeze_before_exit

    freeze_before_exit()
    sys.exit(_exit_code)
