"""PDQNLoss (paper eqs. 13-15) and the update step."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from hermpdqn import keys
from hermpdqn.modules import make_agent
from hermpdqn.objectives import PDQNLoss, PDQNUpdater

DIRECT = ((0,), (1,))
RELAY = ((0,), (1,), ())


def _batch(n: int, obs_dim: int, k: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)

    def obs() -> dict[str, torch.Tensor]:
        return {
            "observation": torch.randn(n, obs_dim, generator=g),
            "achieved_goal": torch.rand(n, 2, generator=g),
            "desired_goal": torch.rand(n, 2, generator=g),
        }

    nxt = obs()
    nxt["reward"] = -torch.ones(n, 1)
    nxt["terminated"] = torch.rand(n, 1, generator=g) < 0.3
    nxt["truncated"] = ~nxt["terminated"] & (torch.rand(n, 1, generator=g) < 0.5)
    nxt["done"] = nxt["terminated"] | nxt["truncated"]
    return TensorDict(
        {
            **obs(),
            "action": {
                "action_type": torch.randint(k, (n,), generator=g),
                "action_params": torch.rand(n, 2, generator=g) * 2 - 1,
            },
            "next": nxt,
        },
        [n],
    )


def _loss(kind: str = "multipass", slots=RELAY, **kw) -> PDQNLoss:
    torch.manual_seed(0)
    agent = make_agent(
        obs_dim=5,
        num_actions=len(slots),
        action_param_slots=slots,
        hidden_sizes=(16, 8),
        qnet_kind=kind,
    )
    # larger output weights than the N(0, 0.01) default so that Q-values are not all ~0
    torch.nn.init.normal_(agent.qnet.module.out.weight, std=1.0)
    return PDQNLoss(agent.actor, agent.qnet, **kw)


@pytest.mark.parametrize("kind", ["multipass", "singlepass"])
def test_losses_touch_disjoint_weights(kind):
    loss = _loss(kind)
    out = loss(_batch(32, 5, 3))
    out["loss_actor"].backward(retain_graph=True)
    assert all(p.grad is None for p in loss.qvalue_network_params.values(True, True))
    assert any(
        p.grad is not None and p.grad.abs().sum() > 0
        for p in loss.actor_network_params.values(True, True)
    )
    for p in loss.actor_network_params.values(True, True):
        p.grad = None
    out["loss_qvalue"].backward()
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))
    assert all(
        p.grad is not None for p in loss.qvalue_network_params.values(True, True) if p.requires_grad
    )


def test_td_target_terminated_vs_truncated_by_hand():
    loss = _loss(gamma=0.9, clamp_target=False)
    b = _batch(4, 5, 3)
    b["next", "reward"] = torch.tensor([[-1.0], [-1.0], [0.0], [-1.0]])
    b["next", "terminated"] = torch.tensor([[False], [True], [True], [False]])
    b["next", "truncated"] = torch.tensor([[True], [False], [False], [False]])
    feats = loss._features(b["next"])
    with torch.no_grad():
        x = loss.actor_network.module.forward_with(
            loss._weights(loss.target_actor_network_params, loss._actor_wkeys), feats
        )
        q = loss.qvalue_network.module.forward_with(
            loss._weights(loss.target_qvalue_network_params, loss._q_wkeys), feats, x
        )
    vmax = q.max(-1).values
    expected = torch.stack(
        [-1 + 0.9 * vmax[0], torch.tensor(-1.0), torch.tensor(0.0), -1 + 0.9 * vmax[3]]
    )
    got = loss.td_target(
        feats, b["next", "reward"].squeeze(-1), b["next", "terminated"].squeeze(-1)
    )
    torch.testing.assert_close(got, expected)
    # and the loss itself uses that target with the stored action's Q (MSE, eq. 13)
    out = loss(b)
    pred = loss.qvalue_network.module(loss._features(b), b[keys.ACTION_PARAMS])
    pred = pred.gather(-1, b[keys.ACTION_TYPE][:, None]).squeeze(-1)
    torch.testing.assert_close(out["loss_qvalue"], ((pred - expected) ** 2).mean())


def test_target_clamp_default_range():
    loss = _loss(gamma=0.99)
    assert loss.target_bounds == pytest.approx((-100.0, 0.0))
    feats = torch.randn(3, 10)
    t = loss.td_target(feats, torch.tensor([5.0, -500.0, -1.0]), torch.tensor([True, True, True]))
    torch.testing.assert_close(t, torch.tensor([0.0, -100.0, -1.0]))


def test_actor_loss_is_minus_sum_over_actions():
    loss = _loss()
    b = _batch(8, 5, 3)
    out = loss(b)
    f = loss._features(b)
    x = loss.actor_network.module(f)
    q = loss.qvalue_network.module(f, x)
    torch.testing.assert_close(out["loss_actor"], -q.sum(-1).mean())


def test_set_keys_and_generic_path_agree():
    loss = _loss()
    b = _batch(8, 5, 3)
    fast = loss(b)
    # the generic TensorDictModule path (used for networks without forward_with)
    loss._actor_fn = loss._q_fn = loss._q_taken_fn = None
    slow = loss(b)
    torch.testing.assert_close(fast["loss_qvalue"], slow["loss_qvalue"])
    torch.testing.assert_close(fast["loss_actor"], slow["loss_actor"])
    loss.set_keys(terminated="my_term")
    b["next", "my_term"] = torch.ones(8, 1, dtype=torch.bool)
    b["next", "terminated"] = torch.zeros(8, 1, dtype=torch.bool)
    out = loss(b)
    torch.testing.assert_close(out["target_value"], torch.tensor(-1.0))


def test_soft_update_moves_targets_by_tau():
    loss = _loss()
    up = PDQNUpdater(loss, tau=0.25, actor_lr=1e-2, qvalue_lr=1e-2)
    before = loss.target_qvalue_network_params.clone()
    before_actor = loss.target_actor_network_params.clone()
    up.step(_batch(16, 5, 3))
    for key, tgt in loss.target_qvalue_network_params.items(True, True):
        src = loss.qvalue_network_params.get(key)
        torch.testing.assert_close(tgt, before.get(key) + 0.25 * (src.data - before.get(key)))
    for key, tgt in loss.target_actor_network_params.items(True, True):
        src = loss.actor_network_params.get(key)
        torch.testing.assert_close(
            tgt, before_actor.get(key) + 0.25 * (src.data - before_actor.get(key))
        )
    assert not torch.equal(
        loss.target_qvalue_network_params.get(("module", "out", "weight")),
        before.get(("module", "out", "weight")),
    )


def test_updater_reduces_q_loss_on_fixed_batch():
    loss = _loss(slots=DIRECT)
    up = PDQNUpdater(loss, qvalue_lr=1e-2, actor_lr=1e-3)
    b = _batch(64, 5, 2)
    first = up.step(b)
    for _ in range(100):
        last = up.step(b)
    assert last["loss_qvalue"] < 0.5 * first["loss_qvalue"]
    assert set(last.keys()) >= {"loss_qvalue", "loss_actor", "grad_norm_qvalue", "grad_norm_actor"}


def test_bad_arguments():
    with pytest.raises(ValueError, match="gamma"):
        _loss(gamma=1.0)
    with pytest.raises(ValueError, match="loss_function"):
        _loss(loss_function="l3")


def _updater_pair(kind: str, slots, **kw) -> tuple[PDQNUpdater, PDQNUpdater]:
    """Two updaters on identically initialised networks: fused (fast) and autograd."""
    out = []
    for fast in (True, False):
        torch.manual_seed(1)
        agent = make_agent(
            obs_dim=5,
            num_actions=len(slots),
            action_param_slots=slots,
            hidden_sizes=kw.get("hidden_sizes", (16, 8)),
            qnet_kind=kind,
            qnet_kwargs={"layer_norm": kw.get("layer_norm", False)},
            bound=kw.get("bound", "invert_gradients"),
        )
        # O(1) output weights, so that Q-values, actor outputs and their gradients are not ~0
        torch.nn.init.normal_(agent.qnet.module.out.weight, std=1.0)
        torch.nn.init.normal_(agent.actor.module.out.weight, std=1.0)
        loss_class = kw.get("loss_class", PDQNLoss)
        loss = loss_class(agent.actor, agent.qnet, loss_function=kw.get("loss_function", "l2"))
        out.append(
            PDQNUpdater(
                loss,
                actor_lr=1e-2,
                qvalue_lr=1e-2,
                tau=0.1,
                actor_max_grad_norm=kw.get("clip", 1.0),
                qvalue_max_grad_norm=kw.get("clip", 1.0),
                hand_differentiated=fast,
            )
        )
    return out[0], out[1]


@pytest.mark.parametrize("kind", ["multipass", "singlepass"])
# CATCH_FIRST: a parameterless action ahead of the others, and one with two parameters (the
# fused multi-pass step reorders its copies, parameterless ones last, and skips their backward).
@pytest.mark.parametrize(
    "slots", [DIRECT, RELAY, ((), (0, 1), (1,))], ids=["direct", "relay", "catch_first"]
)
@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"clip": 0.05},
        {"clip": None, "loss_function": "smooth_l1"},
        {"bound": "tanh"},
        {"layer_norm": True},
        {"layer_norm": True, "hidden_sizes": (32, 16, 8), "loss_function": "smooth_l1"},
    ],
)
def test_fused_step_equals_autograd_step(kind, slots, kw):
    fast, ref = _updater_pair(kind, slots, **kw)
    assert fast.hand_differentiated and not ref.hand_differentiated
    for i in range(15):
        b = _batch(32, 5, len(slots), seed=i % 4)
        mf, mr = fast.step(b), ref.step(b)
        assert set(mf.keys()) == set(mr.keys())
        for key in sorted(mr.keys()):
            torch.testing.assert_close(mf[key], mr[key], rtol=1e-4, atol=1e-5)
    sf, sr = fast.loss.state_dict(), ref.loss.state_dict()
    assert set(sf) == set(sr)
    for key in sr:  # online and target weights of both networks after 15 steps
        torch.testing.assert_close(sf[key], sr[key], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("kind", ["multipass", "singlepass"])
@pytest.mark.parametrize("slots", [DIRECT, RELAY], ids=["direct", "relay"])
def test_fused_step_with_wide_first_layers_equals_autograd_step(kind, slots, monkeypatch):
    """First layers 4x wider than their inputs (as the paper's networks: 14-17 inputs, 128-256
    units) take their weight gradients as (aᵀ·dz)ᵀ, and the parameter gradient through a
    column-major copy of W_p: still autograd's numbers."""
    from hermpdqn.objectives._fused import FusedPDQNStep

    transposed = []
    original = FusedPDQNStep._weight_grad

    def spy(self, dz, a, out):
        transposed.append(4 * a.shape[1] <= dz.shape[1])
        return original(self, dz, a, out)

    monkeypatch.setattr(FusedPDQNStep, "_weight_grad", spy)
    fast, ref = _updater_pair(kind, slots, hidden_sizes=(64, 8))
    for i in range(10):
        b = _batch(32, 5, len(slots), seed=i % 4)
        mf, mr = fast.step(b), ref.step(b)
        for key in sorted(mr.keys()):
            torch.testing.assert_close(mf[key], mr[key], rtol=1e-4, atol=1e-5)
    sf, sr = fast.loss.state_dict(), ref.loss.state_dict()
    for key in sr:
        torch.testing.assert_close(sf[key], sr[key], rtol=1e-4, atol=1e-5)
    # Per step both first layers (actor, Q) took the transposed product, the other layers not.
    assert sum(transposed) == 2 * 10 and not all(transposed)


def test_fused_step_updates_the_policy_weights_in_place():
    torch.manual_seed(0)
    agent = make_agent(obs_dim=5, num_actions=3, action_param_slots=RELAY, hidden_sizes=(16, 8))
    weight = agent.actor.module.out.weight
    up = PDQNUpdater(PDQNLoss(agent.actor, agent.qnet), actor_lr=1e-2)
    before = weight.detach().clone()
    up.step(_batch(16, 5, 3))
    assert up.hand_differentiated
    assert agent.actor.module.out.weight is weight  # same Parameter, new values
    assert not torch.equal(weight.detach(), before)
    assert torch.equal(up.loss.actor_network_params.get(("module", "out", "weight")), weight)


@pytest.mark.parametrize("fast", [True, False])
def test_loss_in_keys_are_all_a_batch_needs(fast: bool) -> None:
    """PDQNLoss.in_keys lists what the loss and the updater read: a batch cut down to exactly
    those keys updates identically to the full batch (what lean replay samples rely on)."""
    a0 = make_agent(obs_dim=5, num_actions=3, action_param_slots=RELAY)
    assert set(map(str, PDQNLoss(a0.actor, a0.qnet).in_keys)) == set(
        map(
            str,
            [
                "observation",
                "achieved_goal",
                "desired_goal",
                ("next", "observation"),
                ("next", "achieved_goal"),
                ("next", "desired_goal"),
                keys.ACTION_TYPE,
                keys.ACTION_PARAMS,
                ("next", "reward"),
                ("next", "terminated"),
            ],
        )
    )
    ups = []
    for _ in range(2):
        torch.manual_seed(0)
        agent = make_agent(obs_dim=5, num_actions=3, action_param_slots=RELAY, hidden_sizes=(16, 8))
        ups.append(
            PDQNUpdater(PDQNLoss(agent.actor, agent.qnet), actor_lr=1e-2, hand_differentiated=fast)
        )
    for i in range(3):
        b = _batch(16, 5, 3, seed=i)
        ma = ups[0].step(b)
        mb = ups[1].step(b.select(*ups[1].loss.in_keys))
        for key in sorted(ma.keys(), key=str):
            assert torch.equal(ma[key], mb[key]), key


def test_fused_optimizer_state_dict_round_trip_and_torch_format():
    fast, ref = _updater_pair("multipass", RELAY)
    for i in range(5):
        fast.step(_batch(32, 5, 3, seed=i))
        ref.step(_batch(32, 5, 3, seed=i))
    # the fused path's optimiser state has torch Adam's format and values
    for o_fast, o_ref in (
        (fast.actor_optim, ref.actor_optim),
        (fast.qvalue_optim, ref.qvalue_optim),
    ):
        s_fast, s_ref = o_fast.state_dict(), o_ref.state_dict()
        assert s_fast["state"].keys() == s_ref["state"].keys()
        for idx, st in s_ref["state"].items():
            for name in ("step", "exp_avg", "exp_avg_sq"):
                torch.testing.assert_close(
                    s_fast["state"][idx][name], st[name], rtol=1e-4, atol=1e-6
                )
    # a fresh fused updater loaded from the checkpoint continues exactly like the original
    fresh, _ = _updater_pair("multipass", RELAY)
    fresh.loss.load_state_dict(fast.loss.state_dict())
    fresh.actor_optim.load_state_dict(fast.actor_optim.state_dict())
    fresh.qvalue_optim.load_state_dict(fast.qvalue_optim.state_dict())
    b = _batch(32, 5, 3, seed=9)
    fast.step(b)
    fresh.step(b)
    for key, value in fast.loss.state_dict().items():
        torch.testing.assert_close(fresh.loss.state_dict()[key], value)


def test_custom_networks_use_the_autograd_path():
    from hermpdqn.modules import ActorParamNet

    class MyActor(ActorParamNet):
        pass

    torch.manual_seed(0)
    agent = make_agent(obs_dim=5, num_actions=3, action_param_slots=RELAY, hidden_sizes=(16, 8))
    mine = MyActor(agent.actor.module.hidden[0].in_features, 2, (16, 8))
    actor = type(agent.actor)(mine, in_keys=agent.actor.in_keys, out_keys=agent.actor.out_keys)
    up = PDQNUpdater(PDQNLoss(actor, agent.qnet))
    assert not up.hand_differentiated
    assert set(up.step(_batch(16, 5, 3)).keys()) >= {"loss_qvalue", "grad_norm_actor"}


@pytest.mark.slow
@pytest.mark.parametrize("layer_norm", [False, True], ids=["plain", "layer_norm"])
def test_compiled_fused_step_equals_autograd_step(layer_norm):
    fast, ref = _updater_pair("multipass", RELAY, layer_norm=layer_norm)
    fast._fused.compile()  # what compile_step=True does
    torch._dynamo.reset()  # no graph of an earlier test to reuse (guards do not pin the instance)
    torch._dynamo.utils.counters.clear()
    for i in range(10):
        b = _batch(32, 5, 3, seed=i % 4)
        mf, mr = fast.step(b), ref.step(b)
        for key in sorted(mr.keys()):
            torch.testing.assert_close(mf[key], mr[key], rtol=1e-4, atol=1e-5)
    # One graph for the whole run: a recompile would cost another full compilation.
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1
    assert fast.compile_seconds is not None and fast.compile_seconds > 0
    assert ref.compile_seconds is None
    for key, value in ref.loss.state_dict().items():
        torch.testing.assert_close(fast.loss.state_dict()[key], value, rtol=1e-4, atol=1e-5)


class _HalvedActorLoss(PDQNLoss):
    """A research loss of the README's kind: it overrides ``losses``, so it runs autograd."""

    def losses(self, *args, **kwargs):
        out = super().losses(*args, **kwargs)
        out["loss_actor"] = 0.5 * out["loss_actor"]
        return out


def _autograd_pair(
    clip: float | None = 1.0, *, steps_per_call: int = 1, generic: bool = False
) -> tuple[PDQNUpdater, PDQNUpdater]:
    """A research-loss updater with the compiled autograd update, and the same one eager.
    ``generic``: the losses run their networks as TensorDictModules (as for networks without
    ``forward_with``), not through ``PDQNLoss._weights``."""
    out = []
    for compiled in (True, False):
        torch.manual_seed(1)
        agent = make_agent(obs_dim=5, num_actions=3, action_param_slots=RELAY, hidden_sizes=(16, 8))
        torch.nn.init.normal_(agent.qnet.module.out.weight, std=1.0)
        torch.nn.init.normal_(agent.actor.module.out.weight, std=1.0)
        loss = _HalvedActorLoss(agent.actor, agent.qnet)
        if generic:
            loss._actor_fn = loss._q_fn = loss._q_taken_fn = None
        out.append(
            PDQNUpdater(
                loss,
                actor_lr=1e-2,
                qvalue_lr=1e-2,
                tau=0.1,
                actor_max_grad_norm=clip,
                qvalue_max_grad_norm=clip,
                compile_step=compiled,
                steps_per_call=steps_per_call,
            )
        )
    return out[0], out[1]


def _assert_same_training(compiled: PDQNUpdater, eager: PDQNUpdater) -> None:
    """Weights, targets and Adam state (what a checkpoint saves) equal to float rounding."""
    for key, value in eager.loss.state_dict().items():
        torch.testing.assert_close(compiled.loss.state_dict()[key], value, rtol=1e-4, atol=1e-5)
    for a, b in (
        (compiled.qvalue_optim, eager.qvalue_optim),
        (compiled.actor_optim, eager.actor_optim),
    ):
        for pa, pb in zip(a.param_groups[0]["params"], b.param_groups[0]["params"], strict=True):
            for name in ("exp_avg", "exp_avg_sq", "step"):
                torch.testing.assert_close(
                    a.state[pa][name], b.state[pb][name], rtol=1e-4, atol=1e-6
                )


@pytest.mark.parametrize(
    "clip", [1.0, pytest.param(None, marks=pytest.mark.slow)], ids=["clipped", "unclipped"]
)
def test_compiled_autograd_update_equals_the_eager_one(clip) -> None:
    """A loss the fused step cannot run, compiled: the eager autograd update's metrics and
    weights to float rounding, over steps whose learning rates a schedule moves, with no
    recompilation after the first step."""
    compiled, eager = _autograd_pair(clip)
    assert not compiled.hand_differentiated
    assert (compiled.update_path, eager.update_path) == ("autograd-compiled", "autograd-eager")
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    for i in range(6):
        if i == 3:  # what optim.lr_schedule does between episodes
            for up in (compiled, eager):
                for optim in (up.actor_optim, up.qvalue_optim):
                    optim.param_groups[0]["lr"] = 3e-3
        b = _batch(32, 5, 3, seed=i % 4)
        if i == 1:
            graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
        mc, me = compiled.step(b), eager.step(b)
        assert set(mc.keys()) == set(me.keys())
        for key in sorted(me.keys()):
            torch.testing.assert_close(mc[key], me[key], rtol=1e-4, atol=1e-5)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs  # no recompile
    assert compiled.compile_seconds is not None and eager.compile_seconds is None
    # a loss over the built-in networks: the whole update is one graph per call
    assert compiled.update_graphs == 1
    # The optimisers keep the state a checkpoint saves: eager Adam continues from it.
    _assert_same_training(compiled, eager)


def test_compiled_autograd_runs_steps_per_call_in_one_graph() -> None:
    """``steps_per_call=3``: seven steps through ``step_many`` (two calls of the three-step
    graph, one of the one-step graph) are the eager loop's updates; later calls reuse both
    graphs."""
    compiled, eager = _autograd_pair(steps_per_call=3)
    assert (compiled.update_graphs, eager.update_graphs) == (None, None)  # chosen at step 1
    fused, _ = _updater_pair("multipass", RELAY)
    assert fused.update_graphs is None
    assert PDQNUpdater(fused.loss, compile_step=True).update_graphs == 1  # compiles lazily
    batches = [_batch(32, 5, 3, seed=i) for i in range(7)]
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    mc = compiled.step_many(batches)
    for b in batches:
        me = eager.step(b)
    assert compiled.update_graphs == 1
    assert compiled._compiled_autograd._graphs_run == {1, 3}
    for key in sorted(me.keys()):
        torch.testing.assert_close(mc[key], me[key], rtol=1e-4, atol=1e-5)
    _assert_same_training(compiled, eager)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    compiled.step_many(batches[:4])
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs


class _RegularisedActorLoss(_HalvedActorLoss):
    """A loss that also calls its actor module directly (an L2 penalty on its output), so its
    gradient does not all flow through ``PDQNLoss._weights``."""

    def losses(self, features, *args, **kwargs):
        out = super().losses(features, *args, **kwargs)
        penalty = self.actor_network.module(features).pow(2).mean()
        out["loss_actor"] = out["loss_actor"] + 1e-2 * penalty
        return out


@pytest.mark.parametrize(
    "generic", [False, pytest.param(True, marks=pytest.mark.slow)], ids=["forward_with", "generic"]
)
def test_compiled_autograd_takes_two_graphs_where_the_loss_reads_weights_itself(
    caplog, generic
) -> None:
    """A loss that calls a network with its own parameters bypasses ``PDQNLoss._weights``: the
    first batch's check sees those parameters receive gradients, so the update takes the
    two-graph form, still the eager update to float rounding. Networks without
    ``forward_with`` (``generic``), run through ``_weights`` as TensorDictModules, do not."""
    pair = _autograd_pair(generic=generic)
    for up in pair:
        up.loss.__class__ = _RegularisedActorLoss
    compiled, eager = pair
    with caplog.at_level("INFO"):
        for i in range(3):
            b = _batch(32, 5, 3, seed=i)
            mc, me = compiled.step(b), eager.step(b)
    assert compiled.update_graphs == 2
    assert "two graphs per step" in caplog.text
    assert compiled.update_path == "autograd-compiled"
    for key in sorted(me.keys()):
        torch.testing.assert_close(mc[key], me[key], rtol=1e-4, atol=1e-5)
    _assert_same_training(compiled, eager)


def test_compiled_autograd_runs_networks_without_forward_with_in_one_graph() -> None:
    """Networks run as TensorDictModules (no ``forward_with``, as a network of one's own) take
    the one-graph form through ``torch.func.functional_call``, equal to the eager update."""
    compiled, eager = _autograd_pair(generic=True, steps_per_call=2)
    batches = [_batch(32, 5, 3, seed=i) for i in range(5)]
    mc = compiled.step_many(batches)
    for b in batches:
        me = eager.step(b)
    assert compiled.update_graphs == 1
    for key in sorted(me.keys()):
        torch.testing.assert_close(mc[key], me[key], rtol=1e-4, atol=1e-5)
    _assert_same_training(compiled, eager)


def test_compiled_autograd_update_falls_back_to_eager(monkeypatch, caplog) -> None:
    def broken_compile(fn, **kwargs):
        def run(*args):
            raise RuntimeError("no C++ compiler")

        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    compiled, eager = _autograd_pair()
    b = _batch(32, 5, 3)
    with caplog.at_level("WARNING"):
        mc, me = compiled.step(b), eager.step(b)
    # one graph failed, then two graphs: the eager step, with one warning each
    assert "torch.compile of the autograd update as one graph failed" in caplog.text
    assert "torch.compile of the autograd update failed" in caplog.text
    assert compiled.update_path == "autograd-eager" and compiled.compile_seconds is None
    for key in sorted(me.keys()):
        torch.testing.assert_close(mc[key], me[key], rtol=0, atol=0)
    for key, value in eager.loss.state_dict().items():
        torch.testing.assert_close(compiled.loss.state_dict()[key], value, rtol=0, atol=0)


def test_failed_compilation_falls_back_to_the_eager_step(monkeypatch, caplog) -> None:
    """A compile that fails (no C++ compiler, say) leaves the buffers alone; the eager step
    runs instead, with a warning, and gives the eager results."""

    def broken_compile(fn, **kwargs):
        def run(*args):
            raise RuntimeError("no C++ compiler")

        return run

    fast, _ = _updater_pair("multipass", RELAY)
    eager, _ = _updater_pair("multipass", RELAY)
    monkeypatch.setattr(torch, "compile", broken_compile)
    fast._fused.compile()
    b = _batch(32, 5, 3)
    with caplog.at_level("WARNING"):
        mf, me = fast.step(b), eager.step(b)
    assert "torch.compile of the update failed" in caplog.text
    for key in sorted(me.keys()):
        torch.testing.assert_close(mf[key], me[key], rtol=0, atol=0)
    for key, value in eager.loss.state_dict().items():
        torch.testing.assert_close(fast.loss.state_dict()[key], value, rtol=0, atol=0)
    fast.step(b)  # and keeps running eagerly
    assert fast._fused._apply_fn is None


def test_a_loss_that_overrides_forward_never_takes_the_fused_path() -> None:
    from hermpdqn.modules import make_actor, make_qnet
    from hermpdqn.objectives import PDQNLoss, PDQNUpdater

    class Custom(PDQNLoss):
        def forward(self, tensordict):  # type: ignore[override]
            return super().forward(tensordict)

    actor, qnet = make_actor(6), make_qnet(6, ((0,), (1,)))
    assert PDQNUpdater(PDQNLoss(actor, qnet)).hand_differentiated
    assert not PDQNUpdater(Custom(make_actor(6), make_qnet(6, ((0,), (1,))))).hand_differentiated


class _DoubleQ(PDQNLoss):
    """A research loss with its own target only: the online networks pick the next action."""

    @torch.no_grad()
    def td_target(self, next_features, reward, terminated):
        online = self._qvalues(
            self.qvalue_network_params,
            next_features,
            self._actor(self.actor_network_params, next_features),
        )
        target = self._qvalues(
            self.target_qvalue_network_params,
            next_features,
            self._actor(self.target_actor_network_params, next_features),
        )
        value = target.gather(-1, online.argmax(-1, keepdim=True)).squeeze(-1)
        return self.bootstrap(reward, terminated, value).clamp(*self.target_bounds)


class _HalfActor(PDQNLoss):
    def losses(self, *args):
        out = super().losses(*args)
        out["loss_actor"] = 0.5 * out["loss_actor"]
        return out


@pytest.mark.parametrize("kind", ["multipass", "singlepass"])
@pytest.mark.parametrize("slots", [DIRECT, RELAY], ids=["direct", "relay"])
def test_a_loss_with_its_own_target_takes_the_fused_path_and_equals_autograd(kind, slots):
    fast, ref = _updater_pair(kind, slots, loss_class=_DoubleQ)
    assert fast.hand_differentiated and fast._fused.custom_target
    assert not ref.hand_differentiated
    plain, _ = _updater_pair(kind, slots)
    assert not plain._fused.custom_target
    differs = False
    for i in range(10):
        b = _batch(32, 5, len(slots), seed=i % 4)
        mf, mr, mp = fast.step(b.clone()), ref.step(b.clone()), plain.step(b.clone())
        for key in sorted(mr.keys()):
            torch.testing.assert_close(mf[key], mr[key], rtol=1e-4, atol=1e-5)
        differs |= not torch.allclose(mf["target_value"], mp["target_value"])
    assert differs, "the double-Q target should differ from eq. 14's"
    for key, value in ref.loss.state_dict().items():
        torch.testing.assert_close(fast.loss.state_dict()[key], value, rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_compiled_fused_step_with_a_custom_target_equals_autograd_step():
    fast, ref = _updater_pair("multipass", RELAY, loss_class=_DoubleQ)
    fast._fused.compile()
    torch._dynamo.reset()
    for i in range(6):
        b = _batch(32, 5, 3, seed=i % 4)
        mf, mr = fast.step(b.clone()), ref.step(b.clone())
        for key in sorted(mr.keys()):
            torch.testing.assert_close(mf[key], mr[key], rtol=1e-4, atol=1e-5)
    # the graph ran (no fall-back to the eager step)
    assert fast._fused._apply_fn is not None and fast.compile_seconds is not None


def test_a_loss_that_overrides_losses_never_takes_the_fused_path() -> None:
    fast, _ = _updater_pair("multipass", DIRECT, loss_class=_HalfActor)
    assert not fast.hand_differentiated and fast.update_path == "autograd-eager"


def test_failure_value_bootstraps_failed_terminals_only() -> None:
    """A terminated step with reward -1 (left the arena) bootstraps from failure_value; a
    success (reward 0, terminated) and a truncation are unchanged. Fused path agrees."""
    gamma = 0.9
    plain, failing = (
        _loss(gamma=gamma, clamp_target=False),
        _loss(gamma=gamma, clamp_target=False, failure_value=-10.0),
    )
    failing.load_state_dict(plain.state_dict())
    b = _batch(4, 5, 3)
    reward = torch.tensor([-1.0, -1.0, 0.0, -1.0])
    terminated = torch.tensor([False, True, True, False])
    feats = plain._features(b["next"])
    base = plain.td_target(feats, reward, terminated)
    torch.testing.assert_close(base[1], torch.tensor(-1.0))
    got = failing.td_target(feats, reward, terminated)
    torch.testing.assert_close(got, base + torch.tensor([0.0, gamma * -10.0, 0.0, 0.0]))
    b["next", "reward"], b["next", "terminated"] = reward[:, None], terminated[:, None]
    fused, slow = (
        PDQNUpdater(failing),
        PDQNUpdater(
            _loss(gamma=gamma, clamp_target=False, failure_value=-10.0), hand_differentiated=False
        ),
    )
    slow.loss.load_state_dict(failing.state_dict())
    assert fused.hand_differentiated and not slow.hand_differentiated
    a, c = fused.step(b.clone()), slow.step(b.clone())
    torch.testing.assert_close(a["target_value"], c["target_value"])
    torch.testing.assert_close(a["loss_qvalue"], c["loss_qvalue"], rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_compiled_fused_step_is_deterministic():
    """Same seed, same batches: two compiled updaters end bit for bit equal (the relay runs
    compile their update, and a seed must give the same numbers on CPU)."""
    states = []
    for _ in range(2):
        fast, _ref = _updater_pair("multipass", RELAY)
        fast._fused.compile()
        for i in range(10):
            fast.step(_batch(32, 5, 3, seed=i % 4))
        states.append(fast.loss.state_dict())
    assert states[0].keys() == states[1].keys()
    for key, value in states[0].items():
        assert torch.equal(value, states[1][key]), key


# ------------------------------------------------------------------ bfloat16 products


def _bf16_pair(
    kind: str, slots, monkeypatch, precision: str = "bfloat16"
) -> tuple[PDQNUpdater, PDQNUpdater]:
    """A fused updater of ``precision`` with the bfloat16 threshold at 0 (every product it
    lowers in bfloat16) and the float32 autograd reference, on identical networks."""
    from hermpdqn.objectives import _fused

    monkeypatch.setattr(_fused, "LARGE_PRODUCT_MACS", 0)
    fast, ref = _updater_pair(kind, slots)
    low = PDQNUpdater(
        fast.loss,
        actor_lr=1e-2,
        qvalue_lr=1e-2,
        tau=0.1,
        actor_max_grad_norm=1.0,
        qvalue_max_grad_norm=1.0,
        matmul_precision=precision,
    )
    return low, ref


@pytest.mark.parametrize("kind", ["multipass", "singlepass"])
@pytest.mark.parametrize("slots", [DIRECT, RELAY], ids=["direct", "relay"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bfloat16_step_follows_the_float32_step_to_bfloat16_rounding(
    kind, slots, seed, monkeypatch
):
    """With every product in bfloat16, one update's losses, diagnostics and (clipped) gradients
    are the float32 ones to bfloat16 rounding, and they are not the float32 ones (the products
    really are lowered). Measured over 24 cases: metrics within 0.01-6 % (the actor loss, a mean of
    values that nearly cancel, within 2e-3 absolute); the Q gradient within
    0.2-2.9 % (norm of the error over the norm); the actor's, a sum over the batch that mostly
    cancels, within 0.3-13 %. A wrong gradient is off by O(1). Several steps are not compared:
    Adam turns the rounding of near-zero gradient entries into full-size steps, so trajectories
    part, as they do between compiled and eager float32 runs."""
    low, ref = _bf16_pair(kind, slots, monkeypatch)
    assert low.hand_differentiated and low._fused.matmul_precision == "bfloat16"
    b = _batch(32, 5, len(slots), seed=seed)
    ml, mr = low.step(b), ref.step(b)
    for key in sorted(mr.keys()):
        torch.testing.assert_close(ml[key], mr[key], rtol=0.1, atol=5e-3)
    fused = low._fused
    for wkeys, grads, params, tol in (
        (low.loss._actor_wkeys, fused.ga, ref.loss.actor_network_params, 0.25),
        (low.loss._q_wkeys, fused.gq, ref.loss.qvalue_network_params, 0.05),
    ):
        g_low = torch.cat([g.reshape(-1) for g in grads])
        g_ref = torch.cat([params.get(k).grad.reshape(-1) for k in wkeys])
        assert not torch.equal(g_low, g_ref)
        assert (g_low - g_ref).norm() <= tol * g_ref.norm()


class _ProductDtypes(torch.utils._python_dispatch.TorchDispatchMode):
    """Records (multiply-adds, input dtype) of every matrix product dispatched through torch's
    ``mm`` / ``addmm``, and (multiply-adds, input dtype) of those through oneDNN in ``onednn``."""

    def __init__(self) -> None:
        super().__init__()
        self.products: list[tuple[int, torch.dtype]] = []
        self.onednn: list[tuple[int, torch.dtype]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        aten = torch.ops.aten
        if func in (aten.mm.default, aten.mm.out):
            a, b = args[0], args[1]
            self.products.append((a.shape[0] * a.shape[1] * b.shape[1], a.dtype))
        elif func is aten.addmm.default:
            a, b = args[1], args[2]
            self.products.append((a.shape[0] * a.shape[1] * b.shape[1], a.dtype))
        elif func is torch.ops.hermpdqn.onednn_linear.default:
            x, w = args[0], args[1]  # x @ wᵀ
            self.onednn.append((x.shape[0] * x.shape[1] * w.shape[0], x.dtype))
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_bfloat16_lowers_exactly_the_large_products(precision):
    """On the relay network at batch 128, ``bfloat16`` runs every product of at least
    LARGE_PRODUCT_MACS multiply-adds (both networks, online and target, forward and backward) in
    bfloat16 and every smaller one in float32; ``float32`` lowers none."""
    from hermpdqn.objectives._fused import LARGE_PRODUCT_MACS

    torch.manual_seed(0)
    agent = make_agent(
        obs_dim=10, num_actions=3, action_param_slots=RELAY, hidden_sizes=(256, 128, 64)
    )
    up = PDQNUpdater(PDQNLoss(agent.actor, agent.qnet), matmul_precision=precision)
    batch = _batch(128, 10, 3)
    with _ProductDtypes() as rec:
        up.step(batch)
    large = [dt for macs, dt in rec.products if macs >= LARGE_PRODUCT_MACS]
    small = [dt for macs, dt in rec.products if macs < LARGE_PRODUCT_MACS]
    assert len(large) >= 10 and len(small) >= 5  # target + online passes, both networks
    assert all(dt == torch.float32 for dt in small)
    expected = torch.bfloat16 if precision == "bfloat16" else torch.float32
    assert all(dt == expected for dt in large)
    # Weights, gradients and optimiser state stay float32.
    assert up._fused.flat.dtype == up._fused.grad_flat.dtype == torch.float32


def _relay_updater(precision: str, library: str = "blas") -> PDQNUpdater:
    torch.manual_seed(0)
    agent = make_agent(
        obs_dim=10, num_actions=3, action_param_slots=RELAY, hidden_sizes=(256, 128, 64)
    )
    return PDQNUpdater(
        PDQNLoss(agent.actor, agent.qnet), matmul_precision=precision, matmul_library=library
    )


def test_bfloat16_backward_keeps_the_forward_passes_float32():
    """``bfloat16_backward`` on the relay network at batch 128: the forward passes are the
    float32 step's (losses and diagnostics bit for bit), the large products of the backward
    pass run in bfloat16 (the gradients are not float32's, but close), and its gradient error is
    a fraction of ``bfloat16``'s, whose forward rounding dominates (measured over six batches:
    the Q gradient's error 10-13x smaller, the actor's 2.5-7x)."""
    from hermpdqn.objectives._fused import LARGE_PRODUCT_MACS

    batch = _batch(128, 10, 3)
    ups = {p: _relay_updater(p) for p in ("float32", "bfloat16", "bfloat16_backward")}
    with _ProductDtypes() as rec:
        metrics = {"bfloat16_backward": ups["bfloat16_backward"].step(batch)}
    metrics |= {p: ups[p].step(batch) for p in ("float32", "bfloat16")}
    large = [dt for macs, dt in rec.products if macs >= LARGE_PRODUCT_MACS]
    assert torch.float32 in large and torch.bfloat16 in large  # forward float32, backward not
    for key in ("loss_qvalue", "loss_actor", "pred_value", "target_value", "td_error"):
        assert torch.equal(metrics["bfloat16_backward"][key], metrics["float32"][key]), key
    for grads, fraction in (("g_q", 0.2), ("g_actor", 0.5)):
        ref = getattr(ups["float32"]._fused, grads)
        err = {
            p: float((getattr(ups[p]._fused, grads) - ref).norm() / ref.norm())
            for p in ("bfloat16", "bfloat16_backward")
        }
        assert 0.0 < err["bfloat16_backward"] < fraction * err["bfloat16"], (grads, err)


def test_matmul_precision_is_checked():
    loss = _loss()
    with pytest.raises(ValueError, match=r"matmul_precision must be one of .*'float16'"):
        PDQNUpdater(loss, matmul_precision="float16")
    with pytest.raises(ValueError, match="needs the fused update"):
        PDQNUpdater(_loss(), hand_differentiated=False, matmul_precision="bfloat16")


# ------------------------------------------------------------------ float32 products through oneDNN


@pytest.mark.parametrize("precision", ["float32", "bfloat16_backward"])
def test_onednn_runs_exactly_the_large_float32_products(precision):
    """With ``matmul_library="onednn"`` on the relay network at batch 128, every float32 product
    of at least LARGE_PRODUCT_MACS multiply-adds (both networks, online and target) runs through
    oneDNN and every smaller one through torch's BLAS; with ``bfloat16_backward`` the backward
    pass's large products stay bfloat16, so only the forward passes' go to oneDNN."""
    from hermpdqn.objectives._fused import LARGE_PRODUCT_MACS

    batch = _batch(128, 10, 3)
    ups = _relay_updater(precision), _relay_updater(precision, "onednn")  # built outside: the
    with _ProductDtypes() as blas:  # oneDNN check at construction runs a product of its own
        ups[0].step(batch)
    with _ProductDtypes() as rec:
        ups[1].step(batch)
    assert blas.onednn == []  # the default library runs none there
    large_f32 = [m for m, dt in blas.products if m >= LARGE_PRODUCT_MACS and dt == torch.float32]
    assert sorted(m for m, _ in rec.onednn) == sorted(large_f32)
    assert all(dt == torch.float32 for _, dt in rec.onednn)
    assert all(m < LARGE_PRODUCT_MACS or dt != torch.float32 for m, dt in rec.products)
    # the target networks' large products too (the target Q-network sees K·B = 384 rows)
    assert 384 * 256 * 128 in [m for m, _ in rec.onednn]
    if precision == "bfloat16_backward":  # the backward pass's large products
        assert any(m >= LARGE_PRODUCT_MACS and dt == torch.bfloat16 for m, dt in rec.products)


def test_onednn_step_equals_the_blas_step_to_float32_rounding():
    """The same float32 step through oneDNN: losses, diagnostics, gradients and updated weights
    are the BLAS step's to float32 rounding (the sums run in another order)."""
    batch = _batch(128, 10, 3)
    blas, dnn = _relay_updater("float32"), _relay_updater("float32", "onednn")
    assert dnn.matmul_library == "onednn" and blas.matmul_library == "blas"
    mb, md = blas.step(batch), dnn.step(batch)
    for key in sorted(mb.keys()):
        torch.testing.assert_close(md[key], mb[key], rtol=1e-5, atol=1e-6)
    for name in ("g_q", "g_actor", "flat", "target_flat"):
        ref, got = getattr(blas._fused, name), getattr(dnn._fused, name)
        assert float((got - ref).norm()) <= 1e-5 * float(ref.norm()), name


def test_matmul_library_is_checked():
    with pytest.raises(ValueError, match=r"matmul_library must be one of .*'mkl'"):
        PDQNUpdater(_loss(), matmul_library="mkl")
    with pytest.raises(ValueError, match="matmul_library='onednn' needs the fused update"):
        PDQNUpdater(_loss(), hand_differentiated=False, matmul_library="onednn")
    assert PDQNUpdater(_loss(), hand_differentiated=False).matmul_library == "blas"


@pytest.mark.slow
def test_compiled_onednn_step_equals_the_eager_one():
    """The compiled step calls oneDNN inside its one graph (``hermpdqn::onednn_linear``) and
    equals the eager oneDNN step to float rounding."""
    eager, compiled = _relay_updater("float32", "onednn"), _relay_updater("float32", "onednn")
    compiled._fused.compile()
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    for i in range(4):
        b = _batch(128, 10, 3, seed=i)
        m1, m2 = eager.step(b), compiled.step(b)
        for key in sorted(m1.keys()):
            torch.testing.assert_close(m2[key], m1[key], rtol=1e-4, atol=1e-5)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["bfloat16", "bfloat16_backward"])
def test_compiled_bfloat16_step_equals_the_eager_one(precision, monkeypatch):
    """The compiled bfloat16 step is the eager bfloat16 step (to float rounding), in one graph."""
    low, _ = _bf16_pair("multipass", RELAY, monkeypatch, precision)
    low2, _ = _bf16_pair("multipass", RELAY, monkeypatch, precision)
    low2._fused.compile()
    torch._dynamo.reset()  # no graph of an earlier test to reuse (guards do not pin the instance)
    torch._dynamo.utils.counters.clear()
    for i in range(10):
        b = _batch(32, 5, 3, seed=i % 4)
        m1, m2 = low.step(b), low2.step(b)
        for key in sorted(m1.keys()):
            torch.testing.assert_close(m2[key], m1[key], rtol=2e-2, atol=2e-3)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1


# ------------------------------------------------------------------ several steps per call


def test_step_many_chunks_steps_and_equals_the_step_loop():
    """step_many with steps_per_call = 3 on 7 batches: two calls of the 3-step graph, then one
    one-step call, and the same updates (to float rounding) as the autograd loop. The graphs are
    stood in for by the eager functions torch.compile would trace (same Python code), so that
    the chunking is tested without a compile; the compiled graphs are tested below (slow)."""
    fast, ref = _updater_pair("multipass", RELAY)
    fused = fast._fused
    calls = {"many": [], "one": 0}

    def many(steps, adam):
        calls["many"].append(len(steps))
        return fused._compute_and_apply_many(steps, adam)

    def one(*args):
        calls["one"] += 1
        return fused._compute_and_apply(*args)

    fused._apply_fn, fused._apply_many_fn, fused.steps_per_call = one, many, 3
    batches = [_batch(32, 5, 3, seed=i) for i in range(7)]
    mf = fast.step_many(batches)
    assert calls == {"many": [3, 3], "one": 1}
    mr = None
    for b in batches:
        mr = ref.step(b)
    for key in sorted(mr.keys()):
        torch.testing.assert_close(mf[key], mr[key], rtol=1e-4, atol=1e-5)
    for key, value in ref.loss.state_dict().items():
        torch.testing.assert_close(fast.loss.state_dict()[key], value, rtol=1e-4, atol=1e-5)
    assert fast.step_many([]) is None


def test_step_many_reads_a_whole_sample_once_with_the_same_updates():
    """Minibatches that offer their rows as one sample (``concatenated``, as the replay buffer
    hands them) give the multi-step graph the same tensors as one TensorDict per step: the same
    updates bit for bit, with the remainder through the one-step graph as before."""
    from hermpdqn.data.buffer import Minibatches

    whole = _batch(7 * 32, 5, 3, seed=11)
    results = []
    for batches in (Minibatches(whole, 32), tuple(whole[i * 32 : (i + 1) * 32] for i in range(7))):
        fast, _ = _updater_pair("multipass", RELAY)
        fused = fast._fused
        seen = []

        def many(steps, adam, fused=fused, seen=seen):
            seen.append([s[5] for s in steps])  # the stored action parameters it was handed
            return fused._compute_and_apply_many(steps, adam)

        fused._apply_fn, fused._apply_many_fn, fused.steps_per_call = (
            fused._compute_and_apply,
            many,
            3,
        )
        fast.step_many(batches)
        results.append((fast.loss.state_dict(), seen))
    (state_a, seen_a), (state_b, seen_b) = results
    assert [len(s) for s in seen_a] == [3, 3]
    for call_a, call_b in zip(seen_a, seen_b, strict=True):
        for ra, rb in zip(call_a, call_b, strict=True):
            assert ra.shape[0] == 32 and torch.equal(ra, rb)
    for key, value in state_b.items():
        assert torch.equal(state_a[key], value), key


def test_adam_scalars_are_torch_adams_step_size_and_bias_correction():
    """The compiled step's Adam scalars for the next steps: ``lr / (1 - beta1^t)`` and
    ``sqrt(1 - beta2^t)`` at each step's count t, per network, as torch.optim.Adam computes them."""
    fast, _ = _updater_pair("multipass", RELAY)
    fused = fast._fused
    fused.steps[0].fill_(4.0)
    fused.steps[1].fill_(9.0)
    fast.actor_optim.param_groups[0]["lr"] = 0.5
    fast.qvalue_optim.param_groups[0]["lr"] = 0.25
    fast.actor_optim.param_groups[0]["betas"] = (0.8, 0.9)
    fast.qvalue_optim.param_groups[0]["betas"] = (0.5, 0.75)
    got = fused._adam_scalars(2)
    assert got.shape == (2, 2, 2)
    expected = [
        [[0.5 / (1 - 0.8**5), (1 - 0.9**5) ** 0.5], [0.25 / (1 - 0.5**10), (1 - 0.75**10) ** 0.5]],
        [[0.5 / (1 - 0.8**6), (1 - 0.9**6) ** 0.5], [0.25 / (1 - 0.5**11), (1 - 0.75**11) ** 0.5]],
    ]
    torch.testing.assert_close(got, torch.tensor(expected), rtol=1e-6, atol=0)


def test_step_many_without_a_multi_step_graph_is_the_step_loop():
    """Eager (no compiled graph), with or without the evaluation average kept, step_many trains
    exactly as the loop of step, bit for bit; the average then moves once, after the last
    batch, at the compounded rate 1 - (1 - tau)^n."""
    tau = 0.01
    for kw in ({}, {"average_tau": tau}):
        ups = []
        for _ in range(2):
            torch.manual_seed(3)
            agent = make_agent(
                obs_dim=5, num_actions=3, action_param_slots=RELAY, hidden_sizes=(16, 8)
            )
            ups.append(PDQNUpdater(PDQNLoss(agent.actor, agent.qnet), **kw))
        start = [a.clone() for a in ups[0].average._averages] if ups[0].average else []
        batches = [_batch(32, 5, 3, seed=i) for i in range(5)]
        m_many = ups[0].step_many(batches)
        for b in batches:
            m_loop = ups[1].step(b)
        for key in sorted(m_loop.keys()):
            assert torch.equal(m_many[key], m_loop[key]), key
        for key, value in ups[1].loss.state_dict().items():
            assert torch.equal(ups[0].loss.state_dict()[key], value), key
        if ups[0].average is not None:
            rate = 1 - (1 - tau) ** len(batches)
            online = [p.detach() for p in ups[0].average._sources]
            for got, s, w in zip(ups[0].average._averages, start, online, strict=True):
                torch.testing.assert_close(got, s + rate * (w - s), rtol=1e-6, atol=1e-7)
            # the loop's per-step average weighs the steps otherwise, but spans as much
            assert not all(
                torch.equal(a, b)
                for a, b in zip(ups[0].average._averages, ups[1].average._averages, strict=True)
            )


def test_average_of_several_steps_at_once_is_the_compounded_rate():
    """update(steps=n) towards fixed weights equals n single updates (hand-computed rate)."""
    from hermpdqn.objectives.averaging import PolyakAverage

    w = torch.nn.Parameter(torch.tensor([1.0, -2.0]))
    params = TensorDict({"w": w}, batch_size=[])
    once, stepwise = PolyakAverage(params, params, 0.1), PolyakAverage(params, params, 0.1)
    with torch.no_grad():
        w.copy_(torch.tensor([3.0, 2.0]))
    once.update(steps=3)
    for _ in range(3):
        stepwise.update()
    expected = torch.tensor([1.0, -2.0]) + (1 - 0.9**3) * torch.tensor([2.0, 4.0])
    torch.testing.assert_close(once._averages[0], expected)
    torch.testing.assert_close(stepwise._averages[0], expected)


@pytest.mark.parametrize("steps_per_call", [1, 2])
def test_compiled_step_follows_a_learning_rate_schedule_without_recompiling(steps_per_call):
    """The learning rates change between episodes (optim.lr_schedule): the compiled graphs read
    them from a tensor, so each graph is traced once, and the updates follow the new rates as
    the autograd step does. Traced by dynamo with the eager backend (no inductor: seconds);
    reading the rate inside the graph made every change a recompile, and the recompile limit
    then failed the run (found on the relay task with optim.lr_schedule=linear)."""
    from torch._dynamo.testing import CompileCounter

    fast, ref = _updater_pair("multipass", RELAY)
    counter = CompileCounter()
    torch._dynamo.reset()
    fast._fused.compile(backend=counter, steps_per_call=steps_per_call)
    for episode in range(4):
        for up in (fast, ref):
            for optim, base in ((up.actor_optim, 1e-2), (up.qvalue_optim, 1e-2)):
                optim.param_groups[0]["lr"] = base * (1.0 - 0.2 * episode)
        batches = [_batch(32, 5, 3, seed=10 * episode + i) for i in range(2)]
        mf = fast.step_many(batches)
        for b in batches:
            mr = ref.step(b)
        for key in sorted(mr.keys()):
            torch.testing.assert_close(mf[key], mr[key], rtol=1e-4, atol=1e-5)
    assert counter.frame_count == 1  # one graph traced (the 2-step one, or the one-step one)
    for key, value in ref.loss.state_dict().items():
        torch.testing.assert_close(fast.loss.state_dict()[key], value, rtol=1e-4, atol=1e-5)


def test_steps_per_call_is_checked():
    fast, _ = _updater_pair("multipass", RELAY)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="steps_per_call must be a positive int"):
            fast._fused.compile(steps_per_call=bad)


@pytest.mark.slow
def test_compiled_multi_step_graph_equals_one_step_graphs():
    """Compiled with steps_per_call = 2: 5 batches run as two 2-step calls and one 1-step call
    (two graphs in all), with the updates of the compiled one-step loop bit for bit (inductor
    emits the same kernels for each unrolled step; full direct runs with steps_per_call=4 also
    reproduce the one-step compiled runs exactly, benchmarks/RESULTS.md)."""
    a, _ = _updater_pair("multipass", RELAY)
    b, _ = _updater_pair("multipass", RELAY)
    a._fused.compile(steps_per_call=2)
    b._fused.compile()
    torch._dynamo.reset()  # no graph of an earlier test to reuse (guards do not pin the instance)
    torch._dynamo.utils.counters.clear()
    for rnd in range(3):
        batches = [_batch(32, 5, 3, seed=10 * rnd + i) for i in range(5)]
        ma = a.step_many(batches)
        for batch in batches:
            mb = b.step(batch)
        for key in sorted(mb.keys()):
            assert torch.equal(ma[key], mb[key]), key
    # The 2-step graph and the one-step graph, which a and b share: the graph reads neither
    # updater's identity (its weights are inputs; Adam's settings constants), so b's first
    # call passes the guards of a's one-step graph instead of compiling its own.
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 2
    for key, value in b.loss.state_dict().items():
        assert torch.equal(a.loss.state_dict()[key], value), key


@pytest.mark.parametrize("kind", ["multipass", "singlepass"])
def test_bfloat16_target_pass_is_the_modules_forward_with(kind, monkeypatch):
    """The bfloat16 step computes the target networks' values itself (to route the products);
    with no product lowered, that is the modules' own forward_with, to float32 rounding."""
    from hermpdqn.objectives import _fused

    monkeypatch.setattr(_fused, "LARGE_PRODUCT_MACS", 2**62)  # nothing lowered
    low, _ = _bf16_pair(kind, RELAY, monkeypatch)
    monkeypatch.setattr(_fused, "LARGE_PRODUCT_MACS", 2**62)
    fused = low._fused
    # Targets apart from the online weights (they start equal), so that a pass reading the
    # online weights would fail.
    fused.target_flat.add_(0.1 * torch.randn_like(fused.target_flat))
    feats = low.loss._features(_batch(32, 5, 3))
    x_own = fused._actor_forward(feats, fused.ta)[2]
    x_ref = fused.actor_net.forward_with(fused.ta, feats)
    torch.testing.assert_close(x_own, x_ref)
    torch.testing.assert_close(
        fused._target_q_values(feats, x_own), fused.qnet.forward_with(fused.tq, feats, x_ref)
    )


def test_step_many_keeps_a_subclass_own_step_and_checks_steps_per_call():
    class Counting(PDQNUpdater):
        calls = 0

        def step(self, batch):
            Counting.calls += 1
            return super().step(batch)

    up = Counting(_loss())
    up.step_many([_batch(16, 5, 3, seed=i) for i in range(3)])
    assert Counting.calls == 3
    for bad in (0, 2.0, False):
        with pytest.raises(ValueError, match="steps_per_call must be a positive int"):
            PDQNUpdater(_loss(), steps_per_call=bad)


def test_action_values_are_what_the_greedy_policy_maximises() -> None:
    """PDQNLoss.action_values: the greedy policy's discrete action is its argmax, from the online
    networks; target=True reads the target networks (equal to the online ones at the start)."""
    from hermpdqn.api import compose_config
    from hermpdqn.app import factory
    from hermpdqn.app.agent import Agent
    from hermpdqn.app.config import validate

    cfg = validate(compose_config(env="relay", algo="hermpdqn", overrides=["logger=none"]))
    env = factory.make_env(cfg, num_envs=32, training=False)
    agent = Agent.from_config(cfg, env)
    td = env.reset()
    q = agent.loss.action_values(td)
    assert q.shape == (32, env.num_actions)
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC):
        acted = agent.greedy_policy("online")(td.clone())
    torch.testing.assert_close(acted.get(keys.ACTION_TYPE), q.argmax(-1))
    torch.testing.assert_close(agent.loss.action_values(td, target=True), q)
