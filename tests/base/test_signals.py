"""decsmu_base.signals: a deferrable stop waits for the held block around it, and only that."""

from __future__ import annotations

import signal
import threading

import pytest

from decsmu_base.signals import deferrable, held


class Stop(BaseException):
    pass


@pytest.fixture
def stop_on_sigusr1():
    calls = []

    def stop(signum, frame):
        calls.append(signum)
        raise Stop

    old = signal.signal(signal.SIGUSR1, deferrable(stop))
    yield calls
    signal.signal(signal.SIGUSR1, old)


def test_outside_a_held_block_the_handler_runs_at_once(stop_on_sigusr1):
    with pytest.raises(Stop):
        signal.raise_signal(signal.SIGUSR1)
        for _ in range(1000):  # the handler runs at the next bytecode check
            pass
    assert stop_on_sigusr1 == [signal.SIGUSR1]


def test_inside_nested_held_blocks_it_waits_for_the_outermost_and_runs_once(stop_on_sigusr1):
    steps = []
    with pytest.raises(Stop):
        with held():
            with held():
                signal.raise_signal(signal.SIGUSR1)
                signal.raise_signal(signal.SIGUSR1)
                steps.extend(range(1000))
            steps.append("inner done")
            assert stop_on_sigusr1 == []
        steps.append("never")
    assert steps[-1] == "inner done" and len(steps) == 1001
    assert stop_on_sigusr1 == [signal.SIGUSR1]  # two signals, one stop
    with held():  # nothing left pending
        pass


def test_a_held_block_on_another_thread_holds_nothing(stop_on_sigusr1):
    inside, release = threading.Event(), threading.Event()

    def worker():
        with held():
            inside.set()
            release.wait(10)

    t = threading.Thread(target=worker)
    t.start()
    try:
        assert inside.wait(10)
        with pytest.raises(Stop):
            signal.raise_signal(signal.SIGUSR1)
            for _ in range(1000):
                pass
    finally:
        release.set()
        t.join(10)
