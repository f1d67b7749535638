"""mango_data.sim.lockstep: servers in spawned worker processes, called in lockstep, failing in one line."""

from __future__ import annotations

import os

import pytest

from mango_data.errors import MangoError
from mango_data.sim.lockstep import Lockstep
from tests.lockstep_servers import Recorder


def test_every_worker_answers_in_its_own_process_and_keeps_its_state():
    with Lockstep(Recorder, [(0,), (1,), (2,)], "test-env") as group:
        first = group.call({w: ("where", (10 * w,)) for w in range(3)})
        assert [first[w][:3] for w in range(3)] == [(0, 0, 1), (1, 10, 1), (2, 20, 1)]
        pids = [first[w][3] for w in range(3)]
        assert pids[0] == os.getpid() and len(set(pids)) == 3  # worker 0 is this process
        again = group.call({2: ("where", (5,)), 0: ("where", (6,))})  # a subset, in any order
        assert again == {2: (2, 5, 2, pids[2]), 0: (0, 6, 2, pids[0])}
        procs = list(group.procs)
    assert group.procs == [] and not any(p.is_alive() for p in procs)


@pytest.mark.parametrize("worker", [0, 1])
def test_a_failure_is_the_same_one_line_in_any_worker_and_the_group_goes_on(worker):
    with Lockstep(Recorder, [(0,), (1,)], "test-env") as group:
        with pytest.raises(MangoError) as caught:
            group.call({0: ("where", (1,)), 1: ("where", (1,)), worker: ("fail", ())})
        assert str(caught.value) == "test-env: ValueError: a bad value"
        with pytest.raises(MangoError, match=rf"^share {worker}: refused$"):  # a MangoError's own text
            group.call({worker: ("refuse", ())})
        # every answer of the failed call was read: the next call gets its own answers
        answers = group.call({0: ("where", (7,)), 1: ("where", (8,))})
        calls = [1 if w == worker else 2 for w in range(2)]  # the failing worker did not count the first call
        assert [answers[w][:3] for w in range(2)] == [(0, 7, calls[0]), (1, 8, calls[1])]


def test_a_worker_that_cannot_start_is_one_line_and_nothing_is_left_running():
    with pytest.raises(MangoError, match=r"^test-env: RuntimeError: worker 1 cannot start: no such device$"):
        Lockstep(Recorder, [(0,), (1, True)], "test-env")
    with pytest.raises(MangoError, match=r"^test-env: RuntimeError: worker 0 cannot start"):
        Lockstep(Recorder, [(0, True), (1,)], "test-env")
    import multiprocessing

    assert multiprocessing.active_children() == []


def test_a_worker_that_dies_is_one_line():
    with Lockstep(Recorder, [(0,), (1,)], "test-env") as group:
        with pytest.raises(MangoError, match=r"^test-env: an evaluation worker process exited unexpectedly$"):
            group.call({1: ("die", ())})
        with pytest.raises(MangoError, match="exited unexpectedly"):
            group.call({1: ("where", (0,))})
