"""Networks, greedy policy and exploration of the P-DQN family (paper §4.1, Figure 4)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from hermpdqn import keys
from hermpdqn.modules import (
    ActorParamNet,
    GoalFeatures,
    InvertGradients,
    MultiPassQNet,
    PDQNExploration,
    SinglePassQNet,
    goal_features,
    goal_features_dim,
    make_agent,
)

DIRECT = ((0,), (1,))
RELAY = ((0,), (1,), ())


def _k_separate_passes(net: MultiPassQNet, f: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """The definition of MP-DQN: K plain passes, pass k on concat(f, xe_k), output k of pass k
    (with ``layer_norm``, each hidden pre-activation standardised over its units first)."""
    outs = []
    for k, slots in enumerate(net.action_param_slots):
        xe = torch.zeros_like(p)
        xe[:, list(slots)] = p[:, list(slots)]
        x = torch.cat([f, xe], dim=-1)
        for layer in net.hidden:
            z = layer(x)
            if net.layer_norm:
                mean, var = z.mean(-1, keepdim=True), z.var(-1, unbiased=False, keepdim=True)
                z = (z - mean) / torch.sqrt(var + 1e-5)
            x = F.leaky_relu(z, 0.01)
        outs.append(net.out(x)[:, k])
    return torch.stack(outs, dim=-1)


@pytest.mark.parametrize("layer_norm", [False, True], ids=["plain", "layer_norm"])
@pytest.mark.parametrize(("slots", "sizes"), [(DIRECT, "direct"), (RELAY, "relay")])
def test_multipass_equals_k_separate_passes(slots, sizes, layer_norm):
    torch.manual_seed(0)
    net = MultiPassQNet(7, 2, slots, sizes, layer_norm=layer_norm)
    f, p = torch.randn(5, 7), torch.rand(5, 2) * 2 - 1
    expected = _k_separate_passes(net, f, p)
    torch.testing.assert_close(net(f, p), expected, rtol=1e-5, atol=1e-6)
    a = torch.randint(len(slots), (5,))
    torch.testing.assert_close(
        net.taken_value_with(net.weights(), f, p, a),
        expected.gather(-1, a[:, None]).squeeze(-1),
        rtol=1e-5,
        atol=1e-6,
    )


def test_layer_norm_keeps_the_weights_and_standardises_every_hidden_layer():
    torch.manual_seed(0)
    plain = SinglePassQNet(7, 2, RELAY, (32, 16))
    normed = SinglePassQNet(7, 2, RELAY, (32, 16), layer_norm=True)
    normed.load_state_dict(plain.state_dict())  # the same weights: LayerNorm learns nothing
    f, p = torch.randn(64, 7) * 5.0, torch.rand(64, 2) * 2 - 1
    x = torch.cat([f, p], -1)
    for layer in normed.hidden:
        z = layer(x)
        x = normed.activation(z)
        standardised = (z - z.mean(-1, keepdim=True)) / z.std(-1, unbiased=False, keepdim=True)
        torch.testing.assert_close(x, F.leaky_relu(standardised, 0.01), rtol=1e-4, atol=1e-4)
    assert not torch.allclose(normed(f, p), plain(f, p))
    # the output does not depend on the scale of a hidden layer's weights (up to LayerNorm's ε)
    with torch.no_grad():
        normed.hidden[1].weight.mul_(10.0)
        normed.hidden[1].bias.mul_(10.0)
    unscaled = SinglePassQNet(7, 2, RELAY, (32, 16), layer_norm=True)
    unscaled.load_state_dict(plain.state_dict())
    torch.testing.assert_close(normed(f, p), unscaled(f, p), rtol=1e-3, atol=1e-4)


def test_multipass_q_ignores_other_actions_params_singlepass_does_not():
    torch.manual_seed(1)
    f, p = torch.randn(4, 7), torch.rand(4, 2) * 2 - 1
    p2 = p.clone()
    p2[:, 1] = -p2[:, 1] + 0.5  # change only TURN's parameter
    mp = MultiPassQNet(7, 2, RELAY, (16, 16), output_init_std=1.0)
    q, q2 = mp(f, p), mp(f, p2)
    torch.testing.assert_close(q[:, 0], q2[:, 0])  # MOVE unchanged
    torch.testing.assert_close(q[:, 2], q2[:, 2])  # CATCH (no parameter) unchanged
    assert (q[:, 1] - q2[:, 1]).abs().min() > 0
    sp = SinglePassQNet(7, 2, RELAY, (16, 16), output_init_std=1.0)
    assert (sp(f, p)[:, 0] - sp(f, p2)[:, 0]).abs().min() > 0


def test_initialisation_and_presets():
    torch.manual_seed(0)
    net = MultiPassQNet(20, 2, RELAY, "relay")
    assert [layer.out_features for layer in net.hidden] == [256, 128, 64]
    assert net.hidden[0].in_features == 22 and net.out.out_features == 3
    assert all(bool((layer.bias == 0).all()) for layer in net.hidden)
    assert 0.005 < net.out.weight.std().item() < 0.015
    # Kaiming normal (leaky ReLU gain): std ≈ sqrt(2 / fan_in)
    assert abs(net.hidden[1].weight.std().item() / (2 / 256) ** 0.5 - 1) < 0.1
    with pytest.raises(ValueError, match="preset"):
        MultiPassQNet(20, 2, RELAY, "huge")
    with pytest.raises(ValueError, match="slots"):
        MultiPassQNet(20, 2, ((0,), (2,)), "direct")


def test_goal_features_layout():
    td = TensorDict(
        {
            "observation": torch.tensor([[5.0, 6.0]]),
            "achieved_goal": torch.tensor([[0.0, 0.0]]),
            "desired_goal": torch.tensor([[3.0, 4.0]]),
        },
        [1],
    )
    out = GoalFeatures()(td)[keys.GOAL_FEATURES]
    torch.testing.assert_close(out, torch.tensor([[5.0, 6.0, 3.0, 4.0, 3.0, 4.0, 5.0]]))
    assert out.shape[-1] == goal_features_dim(2, 2)


def test_inverting_gradients_scaling_and_bounds():
    low, high = torch.tensor([-1.0]), torch.tensor([1.0])
    x = torch.tensor([-1.0, 0.0, 0.5, 1.0, 1.2], requires_grad=True)
    # loss = -Q with dQ/dx = +1 everywhere: gradient of the loss is -1.
    InvertGradients.apply(x, low, high).mul(-1.0).sum().backward()
    # scaled by (high - x)/(high - low): vanishes at the bound, reverses past it.
    torch.testing.assert_close(x.grad, -torch.tensor([1.0, 0.5, 0.25, 0.0, -0.1]))
    x.grad = None
    InvertGradients.apply(x, low, high).sum().backward()  # dQ/dx = -1: loss gradient +1
    torch.testing.assert_close(x.grad, torch.tensor([0.0, 0.5, 0.75, 1.0, 1.1]))


def test_inverting_gradients_never_push_params_past_bounds():
    g = torch.Generator().manual_seed(0)
    low, high = torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0])
    x = (torch.rand(256, 2, generator=g) * 2 - 1).requires_grad_()
    opt = torch.optim.SGD([x], lr=0.9)
    for _ in range(200):
        dq_dx = torch.rand(256, 2, generator=g) * 2 - 1  # ascent direction of Q, |dQ/dx| <= 1
        loss = -(InvertGradients.apply(x, low, high) * dq_dx).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert bool((x >= -1.0).all() and (x <= 1.0).all())

    # A network trained by Adam towards the bounds settles at them (single samples may hover
    # slightly around a bound: momentum and shared weights; the policy clamps what is executed),
    # whereas the same network without the rule runs away.
    def train(invert: bool) -> torch.Tensor:
        torch.manual_seed(0)
        actor = ActorParamNet(5, 2, (16,), bound="invert_gradients")
        opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
        feats = torch.randn(64, 5)
        direction = torch.tensor([1.0, -1.0])  # Q wants slot 0 up and slot 1 down, no limit
        for _ in range(1500):
            y = actor(feats) if invert else actor.out(actor.hidden_with(actor.weights(), feats))
            loss = -(y * direction).sum(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            return actor(feats)

    y = train(invert=True)
    assert 0.95 < y[:, 0].mean() < 1.05 and -1.05 < y[:, 1].mean() < -0.95
    assert bool((y.abs() < 1.2).all()), y.abs().max()
    assert train(invert=False).abs().max() > 2.0


def test_tanh_bound_is_within_bounds():
    net = ActorParamNet(5, 2, (8,), bound="tanh", output_init_std=100.0)
    y = net(torch.randn(100, 5))
    assert bool((y.abs() <= 1.0).all())


def _obs_td(n: int, obs_dim: int) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(n, obs_dim),
            "achieved_goal": torch.rand(n, 2),
            "desired_goal": torch.rand(n, 2),
        },
        [n],
    )


def test_greedy_action_is_argmax_and_deterministic_under_deterministic_type():
    torch.manual_seed(0)
    agent = make_agent(
        obs_dim=6, num_actions=3, action_param_slots=RELAY, hidden_sizes=(16,), eps_init=1.0
    )
    td = _obs_td(32, 6)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out1 = agent.policy(td.clone())
        out2 = agent.policy(td.clone())
    a = out1[keys.ACTION_TYPE]
    assert a.dtype == torch.int64 and a.shape == (32,)
    torch.testing.assert_close(out1[keys.ACTION_PARAMS], out2[keys.ACTION_PARAMS])
    torch.testing.assert_close(a, out2[keys.ACTION_TYPE])
    # the greedy type is the argmax of Q over the (clamped) parameters that are written out
    features = goal_features(td[keys.OBSERVATION], td[keys.ACHIEVED_GOAL], td[keys.DESIRED_GOAL])
    q = agent.qnet.module(features, out1[keys.ACTION_PARAMS])
    torch.testing.assert_close(a, q.argmax(-1))


def test_eps_one_gives_uniform_actions_within_bounds():
    exp = PDQNExploration(3, eps_init=1.0, eps_end=1.0, eps_decay_episodes=10, seed=0)
    n = 30000
    td = TensorDict(
        {
            "action": {
                "action_type": torch.zeros(n, dtype=torch.long),
                "action_params": torch.zeros(n, 2),
            }
        },
        [n],
    )
    out = exp(td)
    counts = torch.bincount(out[keys.ACTION_TYPE], minlength=3).float() / n
    torch.testing.assert_close(counts, torch.full((3,), 1 / 3), atol=0.015, rtol=0)
    p = out[keys.ACTION_PARAMS]
    assert bool((p >= -1).all() and (p <= 1).all())
    hist = torch.histc(p[:, 0], bins=4, min=-1, max=1) / n
    torch.testing.assert_close(hist, torch.full((4,), 0.25), atol=0.015, rtol=0)


def test_exploration_schedule_and_reproducibility():
    exp = PDQNExploration(2, eps_init=1.0, eps_end=0.05, eps_decay_episodes=1000, seed=3)
    assert exp.eps == 1.0
    assert exp.set_episode(500) == pytest.approx(0.525)
    assert exp.step(500) == pytest.approx(0.05)
    assert exp.step(1) == pytest.approx(0.05)
    const = PDQNExploration(2, eps_init=0.05, eps_end=0.05, eps_decay_episodes=0)
    assert const.eps == 0.05

    def run(seed: int) -> torch.Tensor:
        e = PDQNExploration(2, eps_init=0.5, eps_end=0.5, param_noise="ou", seed=seed)
        td = TensorDict(
            {
                "action": {
                    "action_type": torch.zeros(8, dtype=torch.long),
                    "action_params": torch.zeros(8, 2),
                }
            },
            [8],
        )
        return torch.stack([e(td.clone())[keys.ACTION_PARAMS] for _ in range(5)])

    torch.testing.assert_close(run(1), run(1))
    assert not torch.equal(run(1), run(2))
    with pytest.raises(ValueError, match="param_noise"):
        PDQNExploration(2, param_noise="pink")


def test_exploration_noop_under_deterministic():
    exp = PDQNExploration(2, eps_init=1.0, eps_end=1.0, param_noise="gaussian", seed=0)
    td = TensorDict(
        {
            "action": {
                "action_type": torch.zeros(16, dtype=torch.long),
                "action_params": torch.zeros(16, 2),
            }
        },
        [16],
    )
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = exp(td.clone())
    assert bool((out[keys.ACTION_TYPE] == 0).all() and (out[keys.ACTION_PARAMS] == 0).all())


def test_make_agent_rejects_mismatched_num_actions():
    with pytest.raises(ValueError, match="num_actions"):
        make_agent(obs_dim=4, num_actions=2, action_param_slots=RELAY)
