"""The evaluation-only Polyak average of the online weights (eval.networks=average)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from hermpdqn.objectives.averaging import PolyakAverage


def _params() -> tuple[TensorDict, TensorDict]:
    actor = TensorDict(
        {
            "w": torch.nn.Parameter(torch.ones(2, 3)),
            "low": torch.full((2,), -1.0),  # a buffer: copied, never averaged
        },
        batch_size=[],
    )
    qvalue = TensorDict({"net": {"b": torch.nn.Parameter(torch.zeros(4))}}, batch_size=[])
    return actor, qvalue


def test_update_is_the_hand_computed_lerp_of_the_live_weights() -> None:
    actor, qvalue = _params()
    avg = PolyakAverage(actor, qvalue, tau=0.25)
    assert set(avg.params["actor"].keys()) == {"w", "low"}
    assert set(avg.params["qvalue"].keys()) == {"net.b"}
    with torch.no_grad():
        actor["w"].data = torch.full((2, 3), 5.0)  # replaced storage, as the fused update does
        qvalue["net", "b"].fill_(4.0)
        actor["low"].fill_(7.0)
    avg.update()
    assert torch.allclose(avg.params["actor"]["w"], torch.full((2, 3), 1 + 0.25 * 4))  # 2.0
    assert torch.allclose(avg.params["qvalue"]["net.b"], torch.full((4,), 1.0))
    assert torch.equal(avg.params["actor"]["low"], torch.full((2,), -1.0))
    avg.update()
    assert torch.allclose(avg.params["actor"]["w"], torch.full((2, 3), 2 + 0.25 * 3))  # 2.75


def test_state_dict_round_trip_and_bad_tau() -> None:
    actor, qvalue = _params()
    a = PolyakAverage(actor, qvalue, tau=0.5)
    with torch.no_grad():
        actor["w"].fill_(3.0)
    a.update()
    b = PolyakAverage(*_params(), tau=0.5)
    b.load_state_dict(a.state_dict())
    assert torch.equal(b.params["actor"]["w"], a.params["actor"]["w"])
    with pytest.raises(ValueError, match="tau must be in \\(0, 1\\], got 0.0"):
        PolyakAverage(actor, qvalue, tau=0.0)
