"""The bounded busy wait of the lockstep links, on a clock the test moves."""

import pytest

from morph_core.spinwait import WINDOW_WAITS, SpinWait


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


def late_poll_every(clock: Clock, n: int, answer=None):
    """A poll during which the process loses its core for 2 ms every n-th call."""
    calls = []

    def poll():
        calls.append(1)
        if len(calls) % n == 0:
            clock.t += 2e-3
            return answer
        return None

    return poll, calls


def test_one_late_poll_ends_the_polling_and_a_second_in_the_window_makes_it_rest():
    clock = Clock(1e-6)
    spin = SpinWait(10e-3, clock=clock, preempted_s=300e-6, rest_waits=4)
    descheduled, calls = late_poll_every(clock, 5)
    assert spin.wait(descheduled) is None
    assert len(calls) == 5  # it stopped at the late poll, long before the budget
    assert spin.stats()["preempted"] == 1 and spin.stats()["rests"] == 0  # once is no reason to stop
    for _ in range(10):  # answers in time in between: still polling
        poll, _ = answers_after(1)
        assert spin.wait(poll) == "datagram"
    answered_late, late_calls = late_poll_every(clock, 3, answer="datagram")
    assert spin.wait(answered_late) == "datagram"  # a late poll that answers still counts as late
    assert spin.stats()["preempted"] == 2 and spin.stats()["rests"] == 1
    for _ in range(4):
        assert spin.wait(descheduled) is None
    assert len(calls) == 5  # resting: no poll


def test_late_polls_further_apart_than_the_window_never_make_it_rest():
    clock = Clock(1e-6)
    spin = SpinWait(10e-3, clock=clock, preempted_s=300e-6, rest_waits=4)
    for _ in range(5):
        descheduled, _ = late_poll_every(clock, 2)
        assert spin.wait(descheduled) is None
        for _ in range(WINDOW_WAITS):
            poll, _ = answers_after(0)
            assert spin.wait(poll) == "datagram"
    assert spin.stats()["preempted"] == 5 and spin.stats()["rests"] == 0


@pytest.mark.parametrize("budget", [-1e-6, float("nan")])
def test_a_negative_or_nan_budget_is_refused(budget):
    with pytest.raises(ValueError):
        SpinWait(budget)
