"""The bounded busy wait of the lockstep links, on a clock the test moves."""

import pytest

from morph_core.spinwait import SpinWait


class Clock:
    def __init__(self, step_s: float = 1e-6):
        self.t, self.step_s = 0.0, step_s

    def __call__(self) -> float:
        self.t += self.step_s
        return self.t


def answers_after(n: int, value="datagram"):
    calls = []

    def poll():
        calls.append(1)
        return value if len(calls) > n else None

    return poll, calls


def test_it_returns_what_the_poll_gives_once_it_gives_it():
    spin = SpinWait(1e-3, clock=Clock())
    poll, calls = answers_after(3)
    assert spin.wait(poll) == "datagram"
    assert len(calls) == 4
    assert spin.stats() == {"budget_us": 1000.0, "spins": 1, "hits": 1, "preempted": 0, "rests": 0}


def test_without_a_budget_it_never_polls():
    spin = SpinWait(0.0, clock=Clock())
    poll, calls = answers_after(0)
    assert spin.wait(poll) is None
    assert calls == []


def test_a_budget_spent_without_an_answer_gives_none_and_misses_in_a_row_make_it_rest():
    spin = SpinWait(100e-6, clock=Clock(1e-6), misses_to_rest=3, rest_waits=5)
    never, calls = answers_after(10**9)
    for _ in range(3):
        assert spin.wait(never) is None
    assert 3 * 90 < len(calls) <= 3 * 101  # each wait polled for about its budget
    polled = len(calls)
    for _ in range(5):  # resting: the waits block at once
        assert spin.wait(never) is None
    assert len(calls) == polled
    assert spin.wait(never) is None  # and then it polls again
    assert len(calls) > polled
    assert spin.stats()["rests"] == 1 and spin.stats()["hits"] == 0


def test_an_answer_between_misses_starts_the_count_again():
    spin = SpinWait(100e-6, clock=Clock(1e-6), misses_to_rest=2, rest_waits=5)
    never, _ = answers_after(10**9)
    assert spin.wait(never) is None
    poll, _ = answers_after(2)
    assert spin.wait(poll) == "datagram"
    assert spin.wait(never) is None  # one miss since the answer: no rest yet
    poll, calls = answers_after(0)
    assert spin.wait(poll) == "datagram" and calls == [1]
    assert spin.stats()["rests"] == 0


def test_a_late_poll_ends_the_polling_and_late_polls_in_a_row_make_it_rest():
    clock = Clock(1e-6)
    spin = SpinWait(10e-3, clock=clock, preempted_s=300e-6, misses_to_rest=2, rest_waits=4)
    calls = []

    def descheduled():
        calls.append(1)
        if len(calls) % 5 == 0:
            clock.t += 2e-3  # the process lost its core for 2 ms
        return None

    assert spin.wait(descheduled) is None
    assert len(calls) == 5  # it stopped at the late poll, long before the budget
    assert spin.stats()["preempted"] == 1 and spin.stats()["rests"] == 0  # once is no reason to stop
    poll, _ = answers_after(1)
    assert spin.wait(poll) == "datagram"  # and an answer starts the count again
    calls.clear()
    for _ in range(2):
        assert spin.wait(descheduled) is None
    assert len(calls) == 10 and spin.stats()["rests"] == 1  # twice in a row: it rests
    for _ in range(4):
        assert spin.wait(descheduled) is None
    assert len(calls) == 10


@pytest.mark.parametrize("budget", [-1e-6, float("nan")])
def test_a_negative_or_nan_budget_is_refused(budget):
    with pytest.raises(ValueError):
        SpinWait(budget)
