"""Gradient steps per second of the P-DQN/MP-DQN update paths, against an original-style update.

One thread, batch 128, both networks and soft target updates, at the direct (128, 64) and relay
(256, 128, 64) sizes, both Q-networks: ``PDQNUpdater.step`` fused (``hermpdqn.objectives._fused``)
and autograd (``hand_differentiated=False``); a plain-PyTorch update written as the original code
writes it (K-fold repeated Q input, Q step, actor step through the updated Q with inverted
gradients, per-parameter soft-update loop). ``--compile`` adds the compiled fused step (also four
steps per call, in each ``PRECISIONS`` pair of ``matmul_precision`` and ``matmul_library``), the
compiled autograd step of the built-in loss, a research loss overriding ``losses`` (compiled, eager,
four per call) and one overriding ``td_target`` (``examples/double_q_loss.py``, fused). Timings
are interleaved, so load from other processes hits them alike. Run: ``python -m
benchmarks.update_throughput [--quick] [--compile]``; writes its RESULTS.md section."""

from __future__ import annotations

import argparse
import copy
import itertools
import statistics
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from benchmarks._results import section_tag, update_section
from examples.double_q_loss import DoubleQLoss
from hermpdqn.modules import make_agent
from hermpdqn.objectives import PDQNLoss, PDQNUpdater

SETUPS = {
    "direct": {"slots": ((0,), (1,)), "obs_dim": 9, "hidden": (128, 64), "lr": (1e-3, 1e-2)},
    "relay": {"slots": ((0,), (1,), ()), "obs_dim": 10, "hidden": (256, 128, 64), "lr": (1e-5, 1e-3)},
}  # fmt: skip
BATCH = 128
PRECISIONS = (("float32", "onednn"), ("bfloat16", "blas"), ("bfloat16_backward", "blas"), ("bfloat16_backward", "onednn"))  # fmt: skip


def timeit_many(fns: list[Callable[[], object]], n: int, repeats: int) -> list[float]:
    """Median seconds per call of each function over ``repeats`` interleaved blocks of ``n``."""
    for fn in fns:
        for _ in range(max(n // 4, 3)):
            fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, ts in zip(fns, times, strict=True):
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            ts.append((time.perf_counter() - t0) / n)
    return [statistics.median(ts) for ts in times]


def make_updater(
    task: str, qnet_kind: str = "multipass", loss_class: type = PDQNLoss, **kwargs: object
) -> PDQNUpdater:
    """A seeded ``PDQNUpdater`` of ``loss_class`` over fresh ``SETUPS[task]`` networks."""
    cfg = SETUPS[task]
    torch.manual_seed(0)
    agent = make_agent(obs_dim=cfg["obs_dim"], num_actions=len(cfg["slots"]), action_param_slots=cfg["slots"],
                       hidden_sizes=cfg["hidden"], qnet_kind=qnet_kind)  # fmt: skip
    lr_a, lr_q = cfg["lr"]
    return PDQNUpdater(loss_class(agent.actor, agent.qnet), actor_lr=lr_a, qvalue_lr=lr_q, **kwargs)


class HalvedActorLoss(PDQNLoss):
    """A research loss that changes the losses themselves (``losses``): the autograd path."""

    def losses(self, *args: torch.Tensor) -> dict[str, torch.Tensor]:
        out = super().losses(*args)
        out["loss_actor"] = 0.5 * out["loss_actor"]
        return out


def make_batch(n: int, obs_dim: int, k: int) -> TensorDict:
    def obs() -> dict[str, torch.Tensor]:
        g = {f"{k}_goal": torch.rand(n, 2) * 2 - 1 for k in ("achieved", "desired")}
        return {"observation": torch.randn(n, obs_dim), **g}

    nxt = obs()
    nxt["reward"] = -torch.ones(n, 1)
    nxt["terminated"] = torch.rand(n, 1) < 0.05
    action = {"action_type": torch.randint(k, (n,)), "action_params": torch.rand(n, 2) * 2 - 1}
    return TensorDict({**obs(), "action": action, "next": nxt}, [n])


def _orig_mlp(n_in: int, n_out: int, hidden: tuple[int, ...]) -> nn.Module:
    sizes = (n_in, *hidden)
    layers = [
        m for a, b in itertools.pairwise(sizes) for m in (nn.Linear(a, b), nn.LeakyReLU(0.01))
    ]
    return nn.Sequential(*layers, nn.Linear(sizes[-1], n_out))


class OriginalStyleUpdate:
    """An update written the way the original (cycraig/MP-DQN-derived) code writes it."""

    def __init__(
        self, obs_dim: int, slots: tuple[tuple[int, ...], ...], hidden, lrs, multipass: bool
    ):
        self.k = len(slots)
        self.in_dim = obs_dim + 4  # observation + goal as in the original (no extra features)
        self.actor = _orig_mlp(self.in_dim, 2, hidden)
        self.q = _orig_mlp(self.in_dim + 2, self.k, hidden)
        self.actor_t, self.q_t = copy.deepcopy(self.actor), copy.deepcopy(self.q)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=lrs[0])
        self.opt_q = torch.optim.Adam(self.q.parameters(), lr=lrs[1])
        self.slots, self.multipass = slots, multipass

    def qvalues(self, net: nn.Module, s: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        if not self.multipass:
            return net(torch.cat([s, p], 1))
        b = s.shape[0]
        x = torch.cat([s, torch.zeros(b, 2)], 1).repeat(self.k, 1)
        for k, sl in enumerate(self.slots):
            for i in sl:
                x[k * b : (k + 1) * b, self.in_dim + i] = p[:, i]
        out = net(x)
        return torch.stack([out[k * b : (k + 1) * b, k] for k in range(self.k)], 1)

    def step(self, s, a, p, r, s2, term) -> None:
        with torch.no_grad():
            p2 = self.actor_t(s2)
            q2 = self.qvalues(self.q_t, s2, p2).max(1)[0]
            y = (r + (1 - term) * 0.99 * q2).clamp(-100, 0)
        q = self.qvalues(self.q, s, p).gather(1, a.view(-1, 1)).squeeze(1)
        loss_q = F.mse_loss(q, y)
        self.opt_q.zero_grad()
        loss_q.backward()
        nn.utils.clip_grad_norm_(self.q.parameters(), 1.0)
        self.opt_q.step()
        # actor step through the updated, frozen Q with inverted gradients (Hausknecht & Stone)
        with torch.no_grad():
            x = self.actor(s)
        x.requires_grad = True
        qa = self.qvalues(self.q, s, x).sum()
        self.q.zero_grad()
        qa.backward()
        delta = x.grad.data
        inc = delta > 0
        delta[inc] *= (1 - x.data[inc]) / 2
        delta[~inc] *= (x.data[~inc] + 1) / 2
        out = self.actor(s)
        self.opt_a.zero_grad()
        out.backward(-delta)
        nn.utils.clip_grad_norm_(self.actor.parameters(), 1.0)
        self.opt_a.step()
        for net, tgt in ((self.actor, self.actor_t), (self.q, self.q_t)):
            for pt, ps in zip(tgt.parameters(), net.parameters(), strict=True):
                pt.data.copy_(0.001 * ps.data + 0.999 * pt.data)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="short run (fewer repeats)")
    parser.add_argument("--compile", action="store_true", help="also time compile_step=True")
    parser.add_argument("--section-tag", type=section_tag, help="section name suffix (another CPU)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    n, repeats = (30, 3) if args.quick else (200, 7)
    rows = []
    for task, cfg in SETUPS.items():
        slots, obs_dim, hidden, lrs = cfg["slots"], cfg["obs_dim"], cfg["hidden"], cfg["lr"]
        batch = make_batch(BATCH, obs_dim, len(slots))
        obs_keys = ("observation", "achieved_goal", "desired_goal")
        s = torch.cat([batch[k] for k in obs_keys], 1)
        s2 = torch.cat([batch["next", k] for k in obs_keys], 1)
        act, nxt = batch["action"], batch["next"]
        args_orig = (s, act["action_type"], act["action_params"], nxt["reward"].squeeze(1), s2,
                     nxt["terminated"].squeeze(1).float())  # fmt: skip
        for kind in ("multipass", "singlepass"):
            variants: dict[str, dict[str, object]] = {"fast": {}, "autograd": {"hand_differentiated": False}}  # fmt: skip
            if args.compile:
                variants |= {
                    "compiled": {"compile_step": True},
                    # the built-in loss through the compiled autograd update
                    "autograd-compiled": {"compile_step": True, "hand_differentiated": False},
                    # a research loss that overrides losses: the compiled autograd update
                    "research": {"compile_step": True, "loss_class": HalvedActorLoss},
                    "research-eager": {"loss_class": HalvedActorLoss},
                    # one with its own target only (examples/double_q_loss.py): the fused step
                    "research-target": {"compile_step": True, "loss_class": DoubleQLoss},
                    "compiled-spc4": {"compile_step": True, "steps_per_call": 4},
                    "research-spc4": {"compile_step": True, "loss_class": HalvedActorLoss, "steps_per_call": 4},
                    **{f"spc4-{p}{'-onednn' * (lib == 'onednn')}": {"compile_step": True, "steps_per_call": 4, "matmul_precision": p, "matmul_library": lib}
                       for p, lib in PRECISIONS},
                }  # fmt: skip
            torch._dynamo.reset()  # each setup's graphs afresh: dynamo's recompile limit is per function
            updaters = {name: make_updater(task, kind, **kw) for name, kw in variants.items()}
            t_compile = {}  # per call below: one step, or four through step_many (timed per step)
            fns = [(lambda u=u, b=batch: u.step_many([b] * 4)) if "spc4" in name else
                   (lambda u=u, b=batch: u.step(b)) for name, u in updaters.items()]  # fmt: skip
            for name, fn in zip(updaters, fns, strict=False):
                if "compile_step" in variants[name]:
                    t0 = time.perf_counter()
                    t_compile[name] = (fn(), time.perf_counter() - t0)[1]
            paths = {n: (u.update_path, getattr(u._compiled_autograd, "graphs", None)) for n, u in updaters.items()}  # fmt: skip
            base = OriginalStyleUpdate(obs_dim, slots, hidden, lrs, multipass=kind == "multipass")
            fns.append(lambda b=base, a=args_orig: b.step(*a))
            ts = dict(zip([*updaters, "base"], timeit_many(fns, n, repeats), strict=True))
            ts = {k: t / 4 if "spc4" in k else t for k, t in ts.items()}
            rows.append((task, kind, ts, t_compile, paths))
    lines = [
        "Batch 128, one thread; ms per gradient step (Q + actor-parameter net + soft updates), "
        "median of interleaved repeats; speed-up = original-style / ours (fused). "
        "`autograd` is the same updater with `hand_differentiated=False` (the path before the fused update).",
        "",
        "| task | Q-net | ours, fused (ms) | ours, autograd (ms) | original-style (ms) "
        "| speed-up vs original | fused vs autograd | goal |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task, kind, ts, _, _ in rows:
        goal = "<= 1 ms" if task == "direct" else "<= 2.5 ms"
        lines.append(
            f"| {task} | {kind} | {ts['fast'] * 1e3:.3f} | {ts['autograd'] * 1e3:.3f} "
            f"| {ts['base'] * 1e3:.3f} | {ts['base'] / ts['fast']:.2f}x "
            f"| {ts['autograd'] / ts['fast']:.2f}x | {goal} |"
        )
    if args.compile:
        lines += [
            "",
            "`compile_step=True` (`optim.compile_update=true`, the app's default for long runs), "
            "ms per step, interleaved with the rows above. *fused*: the whole hand-differentiated "
            "step as one graph; *autograd compiled*: the compiled autograd update "
            "(hermpdqn/objectives/_compiled.py) of the same built-in loss; *research*: a subclass "
            "overriding `losses` (halved actor loss), which only autograd can run, compiled and "
            "eager; *research, target*: a subclass overriding `td_target` (double-Q), which the "
            "fused step runs. Goal: research compiled / built-in compiled <= 1.5x. The first "
            "step's time includes the compilation. *4 per call*: `steps_per_call=4` (the app's "
            "default), four steps per `step_many` call, ms per step; *precision*: 4 per call with `matmul_precision` float32, then each (precision, `matmul_library`) of `PRECISIONS`.",
            "",
            "| task | Q-net | fused compiled | autograd compiled | autograd compiled / fused "
            "| research compiled | research eager | research compiled / built-in compiled "
            "| research, target, compiled | 4 per call: fused, research, research / fused "
            "| precision (ms): float32, float32 oneDNN, bfloat16, bfloat16_backward, bfloat16_backward oneDNN | first step (s): fused, autograd |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for task, kind, ts, tc, paths in rows:
            ag, fused = ("autograd-compiled", 1), ("fused-compiled", None)  # (path, graphs)
            assert paths["research"] == paths["research-spc4"] == paths["autograd-compiled"] == ag
            assert paths["research-target"] == paths["compiled-spc4"] == fused, paths
            lines.append(
                f"| {task} | {kind} | {ts['compiled'] * 1e3:.3f} "
                f"| {ts['autograd-compiled'] * 1e3:.3f} "
                f"| {ts['autograd-compiled'] / ts['compiled']:.2f}x "
                f"| {ts['research'] * 1e3:.3f} | {ts['research-eager'] * 1e3:.3f} "
                f"| {ts['research'] / ts['compiled']:.2f}x "
                f"| {ts['research-target'] * 1e3:.3f} "
                f"| {ts['compiled-spc4'] * 1e3:.3f}, {ts['research-spc4'] * 1e3:.3f}, "
                f"{ts['research-spc4'] / ts['compiled-spc4']:.2f}x "
                f"| {', '.join(f'{ts[k] * 1e3:.3f}' for k in ['compiled-spc4', *[n for n in ts if n.startswith('spc4-')]])} "
                f"| {tc['compiled']:.0f}, {tc['autograd-compiled']:.0f} |"
            )
    body = "\n".join(lines)
    print(body)
    tag = args.section_tag
    title = "P-DQN / MP-DQN update throughput" + (f" ({tag})" if tag else "")
    update_section("update_throughput" + (f"_{tag}" if tag else ""), title, body)


if __name__ == "__main__":
    main()
