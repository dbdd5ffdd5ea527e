"""The long-lived heap left out of the garbage collector's scans during a run (hermpdqn.app.heap)."""

from __future__ import annotations

import gc
import weakref

import pytest

from hermpdqn.app import heap


class _Node:
    """An object that can sit in a reference cycle and be watched through a weak reference."""

    def __init__(self) -> None:
        self.me = self


def _cycle() -> tuple[_Node, weakref.ref[_Node]]:
    node = _Node()
    return node, weakref.ref(node)


@pytest.fixture(autouse=True)
def _unfrozen_process():
    gc.unfreeze()
    yield
    gc.unfreeze()


def test_a_cycle_alive_when_the_block_opens_is_collected_only_after_it_ends():
    node, alive = _cycle()
    with heap.frozen_heap():
        assert gc.get_freeze_count() > 0
        del node
        gc.collect()
        assert alive() is not None  # frozen: the collector does not look at it
    assert gc.get_freeze_count() == 0
    gc.collect()
    assert alive() is None


def test_objects_created_inside_the_block_are_collected_unless_frozen_on_purpose():
    with heap.frozen_heap():
        transient, transient_alive = _cycle()
        kept, kept_alive = _cycle()
        del transient
        gc.collect()
        assert transient_alive() is None  # created after the freeze: collected as usual
        heap.freeze_new_objects()
        del kept
        gc.collect()
        assert kept_alive() is not None
    gc.collect()
    assert kept_alive() is None


def test_freezing_new_objects_outside_a_block_does_nothing():
    node, alive = _cycle()
    heap.freeze_new_objects()
    assert gc.get_freeze_count() == 0
    del node
    gc.collect()
    assert alive() is None


def test_an_inner_block_leaves_the_outer_one_frozen():
    node, alive = _cycle()
    with heap.frozen_heap():
        with heap.frozen_heap():
            pass
        del node
        gc.collect()
        assert alive() is not None
    assert gc.get_freeze_count() == 0


def test_a_process_that_froze_its_heap_itself_keeps_it_frozen():
    node, alive = _cycle()
    gc.freeze()
    with heap.frozen_heap():
        pass
    assert gc.get_freeze_count() > 0
    del node
    gc.collect()
    assert alive() is not None


def test_a_run_trains_with_its_heap_frozen_and_hands_it_back_unfrozen(tmp_path, monkeypatch):
    from hermpdqn.app import trainer
    from tests.cli import TINY, train_in_process

    during: list[int] = []
    train = trainer.Trainer.train

    def watched(self, logger):
        during.append(gc.get_freeze_count())
        return train(self, logger)

    monkeypatch.setattr(trainer.Trainer, "train", watched)
    result = train_in_process(tmp_path / "run", *TINY)
    assert result.final_eval is not None
    assert during and during[0] > 0
    assert gc.get_freeze_count() == 0
