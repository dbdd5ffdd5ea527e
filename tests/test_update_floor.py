"""benchmarks/update_floor.py: the matrix-product recorder, FLOP count, replay and run-step counts."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks import update_floor as uf  # noqa: E402
from benchmarks.update_throughput import BATCH, SETUPS, make_batch  # noqa: E402
from hermpdqn.modules import make_agent  # noqa: E402
from hermpdqn.objectives import PDQNLoss, PDQNUpdater  # noqa: E402


def test_recorder_counts_every_kind_of_product_with_hand_computed_flops() -> None:
    a, b = torch.randn(3, 4), torch.randn(4, 5)
    out = torch.empty(3, 5)
    with uf.GemmRecorder() as rec:
        torch.mm(a, b)
        torch.mm(a, b, out=out)  # the out= overload (the fused step's weight gradients)
        torch.addmm(torch.zeros(5), a, b)
        F.linear(torch.randn(2, 3), torch.randn(6, 3), torch.randn(6))  # 2x3 @ 3x6
        torch.bmm(torch.randn(2, 3, 4), torch.randn(2, 4, 5))
        torch.baddbmm(torch.zeros(2, 3, 5), torch.randn(2, 3, 4), torch.randn(2, 4, 5))
        a + a  # not a product: not recorded
    shapes = [p[1:] for p in rec.products]
    assert shapes == [(1, 3, 4, 5)] * 3 + [(1, 2, 3, 6)] + [(2, 3, 4, 5)] * 2
    assert uf.flops(rec.products) == 3 * 120 + 2 * 2 * 3 * 6 + 2 * 240


def test_replay_issues_the_recorded_products_and_nothing_else() -> None:
    cfg = SETUPS["direct"]
    agent = make_agent(
        obs_dim=cfg["obs_dim"],
        num_actions=len(cfg["slots"]),
        action_param_slots=cfg["slots"],
        hidden_sizes=cfg["hidden"],
        qnet_kind="multipass",
    )
    updater = PDQNUpdater(PDQNLoss(agent.actor, agent.qnet), actor_lr=1e-3, qvalue_lr=1e-2)
    batch = make_batch(BATCH, cfg["obs_dim"], len(cfg["slots"]))
    with uf.GemmRecorder() as rec:
        updater.step(batch)
    # The fused direct step: forward of both target networks, the online actor and Q-network,
    # and their hand-written backward; every product has the batch (or a multiple) as a side.
    assert len(rec.products) > 10
    assert all(BATCH in (m, k) or m % BATCH == 0 for _, _, m, k, _ in rec.products)
    run = uf.replay_products(rec.products)
    with uf.GemmRecorder() as again:
        run()
    assert [p[1:] for p in again.products] == [p[1:] for p in rec.products]


def test_run_steps_takes_the_median_of_full_budget_hermpdqn_runs(tmp_path: Path) -> None:
    def write(name: str, label: str, updates: int, paper_budget: bool = True) -> None:
        rec = {"label": label, "paper_budget": paper_budget, "run": {"updates": updates}}
        (tmp_path / f"{name}.json").write_text(json.dumps(rec))

    assert uf.run_steps("relay", tmp_path) == (300_000, "budget maximum")
    write("hermpdqn-relay-seed0-ne8", "hermpdqn", 190)
    write("hermpdqn-relay-seed1-ne8", "hermpdqn", 200)
    write("hermpdqn-relay-seed20-ne8", "hermpdqn", 210)
    write("hermpdqn-relay-seed40-ne8-ep100", "hermpdqn", 5, paper_budget=False)  # reduced
    write("hermpdqn-nogsm-relay-seed0-ne8", "hermpdqn-nogsm", 999)  # another variant
    assert uf.run_steps("relay", tmp_path) == (200, "median of 3 HER-MPDQN runs")
    assert uf.run_steps("direct", tmp_path) == (80_000, "budget maximum")
