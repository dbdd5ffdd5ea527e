"""Environment steps per second: the batched TorchRL env against two bare baselines.

Measures, in one run and on one thread (``torch.set_num_threads(1)``):

- ``env``: :class:`hermpdqn.envs.DirectNavigationEnv` driven through the public ``EnvBase.step_and_maybe_reset`` API, auto-reset included, with
  actions written into the TensorDict each step as a policy would;
- (a) ``python``: a tight single-UAV loop of the same dynamics in plain Python floats (``math``
  and ``random``), auto-reset included — already far faster than the original's gym env;
- (b) ``torch``: the same batched dynamics as bare torch ops with no TensorDict or TorchRL
  around them: the same state layout, action handling, reward/done logic, observation and goal
  outputs and partial auto-reset as the env.

Actions are uniformly random and drawn before timing (a pool of 16 batches cycled), so every
variant times only the environment. Each timing is the median over ``--repeats`` blocks.
Before timing, the bare-torch baseline is checked to reproduce the env's trajectory step for
step (same actions, no resets), so the ratios compare the same dynamics.

Run ``python benchmarks/env_throughput.py`` (``--quick`` for a fast smoke run); it rewrites its
section of ``benchmarks/RESULTS.md`` unless ``--no-write``. The relay env is timed alongside
(same API, no baselines of its own).
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hermpdqn.envs import DirectNavigationEnv, RelayNavigationEnv
from hermpdqn.envs.base import (
    ACCEL_SCALE,
    ARENA_HALF_WIDTH,
    DT,
    TARGET_HALF_WIDTH,
    TURN_SCALE,
    TWO_PI,
    any_true,
    as_float,
    reached_xy,
    uav_kinematics,
)

RADIUS = DirectNavigationEnv.goal_radius
POOL = 16


# ----------------------------------------------------------------------------- (a) Python floats
def python_runner(max_steps: int = 100, seed: int = 0) -> Callable[[int], None]:
    """A single UAV in plain Python floats (auto-reset included); ``run(steps)`` steps it."""
    rng = random.Random(seed)
    actions = [(rng.randrange(2), rng.uniform(-1, 1), rng.uniform(-1, 1)) for _ in range(1024)]
    r2 = RADIUS * RADIUS

    def new_episode() -> list[float]:
        return [
            rng.uniform(-1, 1),
            rng.uniform(-1, 1),
            0.0,
            rng.uniform(0, TWO_PI),
            rng.uniform(-TARGET_HALF_WIDTH, TARGET_HALF_WIDTH),
            rng.uniform(-TARGET_HALF_WIDTH, TARGET_HALF_WIDTH),
            0,
        ]

    state = new_episode()

    def run(steps: int) -> None:
        x, y, v, h, tx, ty, t = state
        for i in range(steps):
            k, c0, c1 = actions[i & 1023]
            if k == 0:
                v += ACCEL_SCALE * min(max(c0, -1.0), 1.0)
            else:
                h = (h + TURN_SCALE * min(max(c1, -1.0), 1.0)) % TWO_PI
            cos_h, sin_h = math.cos(h), math.sin(h)
            x += DT * v * cos_h
            y += DT * v * sin_h
            t += 1
            success = (x - tx) ** 2 + (y - ty) ** 2 < r2
            reward = 0.0 if success else -1.0
            observation = (x, y, v, cos_h, sin_h, t / max_steps)
            terminated = success or abs(x) > ARENA_HALF_WIDTH or abs(y) > ARENA_HALF_WIDTH
            if terminated or t >= max_steps:
                x, y, v, h, tx, ty, t = new_episode()
        state[:] = [x, y, v, h, tx, ty, t]
        del reward, observation

    return run


# ----------------------------------------------------------------------------- (b) bare torch
class BareTorchDirect:
    """The direct task as bare torch ops: the env's state layout, kernels and outputs, no framework.

    Uses the same pure functions as the env (``uav_kinematics``, ``reached_xy``, the uint8
    mask views) and the same partial auto-reset, so the difference to the env is the TorchRL /
    TensorDict machinery around the step.
    """

    def __init__(self, n: int, max_steps: int = 100, oob: bool = True, seed: int = 0) -> None:
        self.n, self.max_steps, self.oob = n, max_steps, oob
        self.g = torch.Generator().manual_seed(seed)
        self.s = self.draw(n)

    def uniform(self, shape: tuple[int, ...], low: float, high: float) -> torch.Tensor:
        return torch.rand(shape, generator=self.g).mul_(high - low).add_(low)

    def draw(self, k: int) -> dict[str, torch.Tensor]:
        target = self.uniform((2, k), -TARGET_HALF_WIDTH, TARGET_HALF_WIDTH)
        position = self.uniform((2, k), -1.0, 1.0)
        h = torch.remainder(self.uniform((k,), 0.0, TWO_PI), TWO_PI)
        z = torch.zeros(k)
        return {
            "tx": target[0],
            "ty": target[1],
            "target": target.t().contiguous(),
            "x": position[0],
            "y": position[1],
            "h": h,
            "cos": torch.cos(h),
            "sin": torch.sin(h),
            "v": z,
            "t": z.clone(),
        }

    @staticmethod
    def columns(cols: list[torch.Tensor]) -> torch.Tensor:
        return torch.stack(cols, 0).t()  # the env's [N, k] layout (a transposed [k, N] block)

    def outputs(self, s: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """observation [N, 6], achieved goal [N, 2], desired goal [N, 2]."""
        obs = self.columns(
            [s["x"], s["y"], s["v"], s["cos"], s["sin"], s["t"] * (1.0 / self.max_steps)]
        )
        return obs, self.columns([s["x"], s["y"]]), s["target"]

    def step(self, action_type: torch.Tensor, params: torch.Tensor) -> tuple[torch.Tensor, ...]:
        s = self.s
        a = action_type.to(torch.float32)
        accel = params[:, 0].clamp(-1.0, 1.0).mul_((1.0 - a) * ACCEL_SCALE)
        turn = params[:, 1].clamp(-1.0, 1.0).mul_(a * TURN_SCALE)
        s["x"], s["y"], s["v"], s["h"], s["cos"], s["sin"] = uav_kinematics(
            s["x"], s["y"], s["v"], s["h"], accel, turn
        )
        s["t"] = t = s["t"] + 1.0
        success = reached_xy(s["x"], s["y"], s["tx"], s["ty"], RADIUS)
        terminated = success
        if self.oob:
            terminated = success | (torch.maximum(s["x"].abs(), s["y"].abs()) > ARENA_HALF_WIDTH)
        truncated = (t >= self.max_steps) & ~terminated
        done = terminated | truncated
        reward = as_float(success).sub_(1.0)
        next_outputs = self.outputs(s)
        reset_outputs = next_outputs
        if any_true(done):  # auto-reset of the finished envs only, as the env does
            index = done.nonzero().squeeze(-1)
            fresh = self.draw(index.numel())
            for k, val in s.items():
                val.index_copy_(0, index, fresh[k])
            obs_rows, pos_rows, _ = self.outputs(fresh)
            reset_outputs = (
                next_outputs[0].index_copy(0, index, obs_rows),
                next_outputs[1].index_copy(0, index, pos_rows),
                s["target"],
            )
        return next_outputs, reward, terminated, truncated, reset_outputs


def check_same_dynamics(n: int = 8, steps: int = 50) -> None:
    """The bare-torch baseline reproduces the env's trajectory (same start, same actions)."""
    env = DirectNavigationEnv(n, max_steps=10_000, out_of_bounds_terminates=False, seed=0)
    bare = BareTorchDirect(n, max_steps=10_000, oob=False)
    td = env.reset()
    bare.s = {k: v.clone() for k, v in env._s.items()}
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        a, p = torch.randint(0, 2, (n,), generator=g), torch.rand(n, 2, generator=g) * 2 - 1
        td["action"] = {"action_type": a, "action_params": p}
        out, td = env.step_and_maybe_reset(td)
        (obs, _, _), reward, _, _, _ = bare.step(a, p)
        if not (
            torch.equal(obs, out["next", "observation"])
            and torch.equal(reward, out["next", "reward"].squeeze(-1))
        ):
            raise AssertionError("bare-torch baseline diverged from the env")


def bare_torch_runner(n: int) -> Callable[[int], None]:
    bare = BareTorchDirect(n)
    pool = [(torch.randint(0, 2, (n,)), torch.rand(n, 2) * 2 - 1) for _ in range(POOL)]

    def run(steps: int) -> None:
        for i in range(steps):
            bare.step(*pool[i % POOL])

    return run


def env_runner(env_cls: type, n: int) -> Callable[[int], None]:
    env = env_cls(n, seed=0)
    k = env.num_actions
    pool = [(torch.randint(0, k, (n,)), torch.rand(n, 2) * 2 - 1) for _ in range(POOL)]
    td = env.reset()

    def run(steps: int) -> None:
        nonlocal td
        for i in range(steps):
            action_type, params = pool[i % POOL]
            td.set("action", {"action_type": action_type, "action_params": params})
            _, td = env.step_and_maybe_reset(td)

    return run


def time_interleaved(
    runners: dict[str, Callable[[int], None]], steps: dict[str, int], repeats: int
) -> dict[str, float]:
    """Median seconds per block of each runner, blocks interleaved so load changes hit all alike."""
    for name, run in runners.items():
        run(max(1, steps[name] // 10))  # warm-up
    times: dict[str, list[float]] = {name: [] for name in runners}
    for _ in range(repeats):
        for name, run in runners.items():
            start = time.perf_counter()
            run(steps[name])
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="short blocks, for a smoke run")
    parser.add_argument("--repeats", type=int, default=7, help="timed blocks per variant")
    parser.add_argument("--no-write", action="store_true", help="do not update RESULTS.md")
    args = parser.parse_args()
    torch.set_num_threads(1)
    check_same_dynamics()

    sizes = [1, 64, 1024, 16384]
    # steps per timed block: about `budget` UAV-steps, clamped so that small batches do not
    # take minutes and large ones are not over in a few milliseconds
    budget, low, high = (20_000, 20, 200) if args.quick else (400_000, 200, 2000)
    repeats = 3 if args.quick else args.repeats
    rows = []
    for n in sizes:
        steps = min(max(budget // n, low), high)
        runners = {
            "env": env_runner(DirectNavigationEnv, n),
            "torch": bare_torch_runner(n),
            "python": python_runner(seed=n),
            "relay": env_runner(RelayNavigationEnv, n),
        }
        counts = {"env": steps, "torch": steps, "python": budget // 2, "relay": steps}
        t = time_interleaved(runners, counts, repeats)
        rate = {name: (1 if name == "python" else n) * counts[name] / t[name] for name in t}
        rows.append((n, rate))
        print(
            f"num_envs={n:6d}  env {rate['env'] / 1e6:8.3f} M/s  bare torch {rate['torch'] / 1e6:8.3f} M/s  "
            f"python {rate['python'] / 1e6:6.3f} M/s  env/python {rate['env'] / rate['python']:7.2f}x  "
            f"bare-torch/env {rate['torch'] / rate['env']:5.2f}x  relay env {rate['relay'] / 1e6:8.3f} M/s",
            flush=True,
        )

    body = [
        f"UAV steps per second (median of {repeats} interleaved blocks), one thread. "
        "env = `DirectNavigationEnv` through `step_and_maybe_reset` (auto-reset included, actions "
        "written into the TensorDict each step); (a) one UAV of the same dynamics in a "
        "plain-Python-floats loop; (b) the same batched dynamics as bare torch ops, no framework "
        "(checked to reproduce the env's trajectory). Goals at 16384: env / (a) >= 10, "
        "(b) / env <= 2. The relay column is `RelayNavigationEnv` through the same API (no "
        "baseline of its own).",
        "",
        "| num_envs | env (M steps/s) | (b) bare torch (M/s) | (a) Python loop (M/s) | env / (a) | (b) / env | relay env (M/s) |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for n, rate in rows:
        body.append(
            f"| {n} | {rate['env'] / 1e6:.3f} | {rate['torch'] / 1e6:.3f} | {rate['python'] / 1e6:.3f} | "
            f"{rate['env'] / rate['python']:.2f} | {rate['torch'] / rate['env']:.2f} | {rate['relay'] / 1e6:.3f} |"
        )
    if args.quick:
        body.append("\n(`--quick` run: short blocks, noisy.)")
    if not args.no_write:
        from benchmarks._results import update_section

        update_section("env_throughput", "Environment throughput", "\n".join(body))


if __name__ == "__main__":
    main()
