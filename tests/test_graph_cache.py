"""Saved update graphs (hermpdqn.objectives.graph_cache) and the key the app names them by."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from hermpdqn.modules import make_agent
from hermpdqn.objectives import PDQNLoss, PDQNUpdater
from hermpdqn.objectives.graph_cache import GraphCache

RELAY = ((0,), (1,), ())


def _batch(n: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)

    def obs() -> dict[str, torch.Tensor]:
        return {
            "observation": torch.randn(n, 5, generator=g),
            "achieved_goal": torch.rand(n, 2, generator=g),
            "desired_goal": torch.rand(n, 2, generator=g),
        }

    nxt = {**obs(), "reward": -torch.ones(n, 1), "terminated": torch.rand(n, 1, generator=g) < 0.3}
    action = {
        "action_type": torch.randint(3, (n,), generator=g),
        "action_params": torch.rand(n, 2, generator=g) * 2 - 1,
    }
    return TensorDict({**obs(), "action": action, "next": nxt}, [n])


def _updater(cache: GraphCache | None, *, tau: float = 0.01) -> PDQNUpdater:
    torch.manual_seed(3)
    agent = make_agent(obs_dim=5, num_actions=3, action_param_slots=RELAY, hidden_sizes=(16, 8))
    torch.nn.init.normal_(agent.qnet.module.out.weight, std=1.0)
    return PDQNUpdater(
        PDQNLoss(agent.actor, agent.qnet),
        tau=tau,
        compile_step=True,
        steps_per_call=2,
        graph_cache=cache,
    )


def _train(updater: PDQNUpdater) -> dict[str, torch.Tensor]:
    for call in range(3):
        updater.step_many([_batch(16, seed=2 * call + j) for j in range(2)])
    return {k: v.clone() for k, v in updater.loss.state_dict().items()}


def test_a_saved_graph_loads_in_a_new_updater_and_trains_bit_for_bit_alike(tmp_path: Path):
    """The first updater compiles ahead of time and saves; a second one loads the file (no new
    trace) and both train exactly as the plain ``torch.compile`` of the same step; an updater
    whose saved guards fail (another tau) compiles its own graph and trains as its plain twin."""
    cache = GraphCache(tmp_path, "k1")
    plain = _train(_updater(None))
    torch._dynamo.reset()
    first = _updater(cache)
    saved = _train(first)
    assert cache.path("fused-many").is_file()
    assert first._fused._apply_many_fn.loaded is False
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    second = _updater(cache)
    loaded = _train(second)
    assert second._fused._apply_many_fn.loaded is True
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 0  # nothing traced
    for key, value in plain.items():
        assert torch.equal(saved[key], value), key
        assert torch.equal(loaded[key], value), key
    # The same key but another tau: the saved graph's guards on the step's attributes fail.
    other = _updater(cache, tau=0.02)
    mine = _train(other)
    assert other._fused._apply_many_fn.loaded is False
    twin = _train(_updater(None, tau=0.02))
    for key, value in twin.items():
        assert torch.equal(mine[key], value), key


def _train_both(updater: PDQNUpdater) -> dict[str, torch.Tensor]:
    """Both graphs: several steps per call, then single steps (an episode's remainder)."""
    for call in range(2):
        updater.step_many([_batch(16, seed=2 * call + j) for j in range(2)])
        updater.step(_batch(16, seed=10 + call))
    return {k: v.clone() for k, v in updater.loss.state_dict().items()}


def test_the_second_graph_is_saved_and_loaded_beside_the_first(tmp_path: Path):
    """The one-step graph is traced while the step holds the saved multi-step graph (the
    guards' state pickles the step's attributes): both are saved, and both load."""
    cache = GraphCache(tmp_path, "k3")
    plain = _train_both(_updater(None))
    torch._dynamo.reset()
    saved = _train_both(_updater(cache))
    assert cache.path("fused-many").is_file() and cache.path("fused-one").is_file()
    assert not list(tmp_path.glob("*.unsupported"))
    torch._dynamo.reset()
    second = _updater(cache)
    loaded = _train_both(second)
    assert second._fused._apply_many_fn.loaded and second._fused._apply_fn.loaded
    for key, value in plain.items():
        assert torch.equal(saved[key], value), key
        assert torch.equal(loaded[key], value), key


def test_a_graph_torch_cannot_save_is_marked_and_compiled_as_usual(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """An ahead-of-time compile that fails leaves a marker with its error; a later process
    then compiles the usual way without trying again, and trains alike."""
    import torch._dynamo.aot_compile as aot

    calls = []

    def fail(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("this graph cannot be saved")

    monkeypatch.setattr(aot, "aot_compile_fullgraph", fail)
    cache = GraphCache(tmp_path, "k4")
    plain = _train(_updater(None))
    trained = _train(_updater(cache))
    marker = cache.unsupported_path("fused-many")
    assert "this graph cannot be saved" in marker.read_text()
    assert not cache.path("fused-many").exists() and len(calls) == 1
    again = _updater(cache)
    retrained = _train(again)
    assert len(calls) == 1  # not tried again
    assert not hasattr(again._fused._apply_many_fn, "loaded")  # torch.compile's own
    for key, value in plain.items():
        assert torch.equal(trained[key], value), key
        assert torch.equal(retrained[key], value), key


def test_a_damaged_file_is_compiled_again(tmp_path: Path):
    cache = GraphCache(tmp_path, "k2")
    cache.path("fused-many").write_bytes(b"not a graph")
    updater = _updater(cache)
    trained = _train(updater)
    assert updater._fused._apply_many_fn.loaded is False
    for key, value in _train(_updater(None)).items():
        assert torch.equal(trained[key], value), key
    # ... and the damaged file was replaced by a good one
    assert cache.path("fused-many").read_bytes() != b"not a graph"


def test_compiled_needs_a_bound_method(tmp_path: Path):
    with pytest.raises(TypeError, match="bound method"):
        GraphCache(tmp_path, "k").compiled("f", lambda x: x, (torch.ones(1),))


# ---------------------------------------------------------------------------- the app's key
def _config(*overrides: str):
    from hermpdqn.api import compose_config
    from hermpdqn.app.config import validate

    picked = {"env": "direct", "algo": "hermpdqn"}
    rest = []
    for o in overrides:
        key, _, value = o.partition("=")
        if key in picked:
            picked[key] = value
        else:
            rest.append(o)
    return validate(compose_config(picked["env"], picked["algo"], rest))


def _key(*overrides: str, precision: str = "float32", library: str = "blas") -> str | None:
    from hermpdqn.app.graph_key import update_graph_key

    cfg = _config(*overrides)
    return update_graph_key(cfg, matmul_precision=precision, matmul_library=library)


def test_the_key_is_shared_across_seeds_and_changes_with_what_shapes_the_update():
    base = _key("env=direct")
    assert base is not None and base == _key("env=direct", "seed=5", "episodes=30")
    assert base == _key("env=direct", "logger=none", "checkpoint.interval_episodes=7")
    different = {
        _key("env=relay"),
        _key("env=direct", "algo=herpdqn"),
        _key("env=direct", "optim.tau=0.01"),
        _key("env=direct", "optim.steps_per_call=2"),
        _key("env=direct", "loss.gamma=0.9"),
        _key("env=direct", "agent.hidden_sizes=[32,16]"),
        _key("env=direct", "optim.batch_size=64"),
        _key("env=direct", precision="bfloat16_backward"),
        _key("env=direct", library="onednn"),
    }
    assert base not in different and len(different) == 9


def test_the_key_changes_with_torch_threads_and_a_loss_class_of_ones_own(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    base = _key("env=direct")
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(threads + 1)
        assert _key("env=direct") != base
    finally:
        torch.set_num_threads(threads)
    module = tmp_path / "my_loss_module.py"
    module.write_text(
        "from hermpdqn.objectives import PDQNLoss\nclass MyLoss(PDQNLoss):\n    pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    mine = _key("env=direct", "loss._target_=my_loss_module.MyLoss")
    assert mine is not None and mine != base
    module.write_text(module.read_text() + "# edited\n")
    import importlib

    import my_loss_module

    importlib.reload(my_loss_module)
    assert _key("env=direct", "loss._target_=my_loss_module.MyLoss") != mine


@pytest.mark.parametrize(
    "variable", ["ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_ENABLE_INSTRUCTIONS"]
)
def test_the_key_changes_with_an_instruction_set_cap(
    variable: str, monkeypatch: pytest.MonkeyPatch
):
    """A graph compiled for AVX-512 must not load where inductor or a library is kept to AVX2:
    its guards do not check the environment."""
    base = _key("env=direct")
    monkeypatch.setenv(variable, "avx2")
    assert _key("env=direct") != base


def test_saved_graphs_is_on_by_default():
    assert _config().saved_graphs is True
    assert _config("saved_graphs=false").saved_graphs is False


def test_the_folder_keeps_the_files_used_last(tmp_path: Path):
    import os

    cache = GraphCache(tmp_path, "new", keep=2)
    for age, name in enumerate(["old-a.pt2", "old-b.pt2", "old-c.pt2"]):
        (tmp_path / name).write_bytes(b"x")
        os.utime(tmp_path / name, (1000 + age, 1000 + age))
    cache._prune()
    assert sorted(f.name for f in tmp_path.glob("*.pt2")) == ["old-b.pt2", "old-c.pt2"]
