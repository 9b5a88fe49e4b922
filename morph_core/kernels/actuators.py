"""The actuator monitor's per-step work, compiled: the three channels' models and tests in one call.

The same arithmetic as :class:`autopilot.actuators._Channel` (its ``step`` and ``_judge``), channel by
channel in the order elevator, throttle, span: every expression keeps Python's order of operations,
``min``/``max`` follow Python's rule (the first argument wins a tie or a NaN), ``exp`` and ``sqrt`` are
the C library's. The Python objects per step (three channels, a deque of tuples each, a Finding) become
one float buffer and one ring of the last window's (t, model, filtered) per channel.

Layouts:

- ``state``: ``N_CHANNEL`` slots per channel (``C_*`` offsets), NaN for the Python path's None, then
  ``N_OUT`` slots per channel for what was found this step (``O_*``: kind 0 none, 1 stuck, 2 slow;
  position; rate);
- ``ring``: shape (3, capacity, 3), a channel's window as a circular buffer (``C_HEAD`` its oldest entry,
  ``C_COUNT`` how many). The caller keeps the capacity above what a window can hold at the smallest
  step seen (:func:`ring_capacity`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .physics import _py_max, _py_min

CHANNEL_FIELDS = (
    "rate",  # model's rate limit per s (inf: none)
    "lag",  # model's lag, s (<= 0: none)
    "move_min",  # a clear move in a window
    "gap_min",  # a clear gap between model and measurement
    "model",  # NaN: no model yet (the first sample sets it)
    "filtered",
    "var",
    "stuck_since",  # NaN: None
    "slow_since",
    "gap_since",
    "head",
    "count",
)
N_CHANNEL = len(CHANNEL_FIELDS)
(C_RATE, C_LAG, C_MOVE_MIN, C_GAP_MIN, C_MODEL, C_FILTERED, C_VAR, C_STUCK, C_SLOW, C_GAP, C_HEAD, C_COUNT) = range(
    N_CHANNEL
)
N_OUT = 3
O_KIND, O_POSITION, O_RATE = range(N_OUT)
B_OUT = 3 * N_CHANNEL
N_STATE = B_OUT + 3 * N_OUT
KIND_NONE, KIND_STUCK, KIND_SLOW = 0, 1, 2
_UNSET = (C_MODEL, C_FILTERED, C_STUCK, C_SLOW, C_GAP)


def new_state(rates, lags, move_mins, gap_mins) -> np.ndarray:
    """The buffer for three channels with these models and thresholds, every channel reset."""
    state = np.zeros(N_STATE)
    for i in range(3):
        b = i * N_CHANNEL
        state[b + C_RATE], state[b + C_LAG] = rates[i], lags[i]
        state[b + C_MOVE_MIN], state[b + C_GAP_MIN] = move_mins[i], gap_mins[i]
        reset_channel(state, i)
    return state


def reset_channel(state: np.ndarray, i: int) -> None:
    """Channel ``i`` starts again (as ``_Channel.reset``): no model, no evidence, an empty window."""
    b = i * N_CHANNEL
    for k in _UNSET:
        state[b + k] = math.nan
    state[b + C_VAR] = state[b + C_HEAD] = state[b + C_COUNT] = 0.0


def ring_capacity(window_s: float, dt_s: float) -> int:
    """Entries a window can hold when samples come ``dt_s`` apart (or more): one per step, both ends."""
    return int(window_s / dt_s) + 4


def new_ring(capacity: int) -> np.ndarray:
    return np.zeros((3, capacity, 3))


def grown_ring(state: np.ndarray, ring: np.ndarray, capacity: int) -> np.ndarray:
    """``ring`` copied into one of ``capacity`` entries, each window oldest first (heads set to 0)."""
    out = new_ring(capacity)
    cap = ring.shape[1]
    for i in range(3):
        b = i * N_CHANNEL
        head, count = int(state[b + C_HEAD]), int(state[b + C_COUNT])
        for j in range(count):
            out[i, j] = ring[i, (head + j) % cap]
        state[b + C_HEAD] = 0.0
    return out


@njit(cache=True)
def _channel(state, ring, i, t_s, dt, command, measured, window_s, filter_s, noise_s, slow_ratio, confirm_s, slow_s):
    b = i * N_CHANNEL
    o = B_OUT + i * N_OUT
    state[o + O_KIND] = KIND_NONE
    cap = ring.shape[1]
    head, count = int(state[b + C_HEAD]), int(state[b + C_COUNT])
    if math.isnan(state[b + C_MODEL]):
        state[b + C_MODEL] = state[b + C_FILTERED] = measured
        j = (head + count) % cap
        ring[i, j, 0], ring[i, j, 1], ring[i, j, 2] = t_s, measured, measured
        state[b + C_COUNT] = count + 1
        return 0
    model, lag, rate = state[b + C_MODEL], state[b + C_LAG], state[b + C_RATE]
    target = command if lag <= 0 else model + (command - model) * (1 - math.exp(-dt / lag))
    move = target - model
    if math.isfinite(rate):
        move = _py_max(-rate * dt, _py_min(rate * dt, move))
    model += move
    a = dt / (filter_s + dt)
    filtered = state[b + C_FILTERED]
    resid = measured - filtered
    filtered += a * resid
    var = state[b + C_VAR]
    var += dt / (noise_s + dt) * (resid * resid - var)
    state[b + C_MODEL], state[b + C_FILTERED], state[b + C_VAR] = model, filtered, var
    j = (head + count) % cap
    ring[i, j, 0], ring[i, j, 1], ring[i, j, 2] = t_s, model, filtered
    count += 1
    while count and ring[i, head, 0] < t_s - window_s - 1e-9:
        head = (head + 1) % cap
        count -= 1
    state[b + C_HEAD], state[b + C_COUNT] = head, count
    # the judgement (_Channel._judge)
    t0, m0, y0 = ring[i, head, 0], ring[i, head, 1], ring[i, head, 2]
    last = (head + count - 1) % cap
    m1, y1 = ring[i, last, 1], ring[i, last, 2]
    if t_s - t0 < window_s - 1e-9:
        return 0
    sigma = math.sqrt(var) * math.sqrt(0.5 * 0.01 / filter_s)
    move_min = state[b + C_MOVE_MIN]
    dm, dy = m1 - m0, y1 - y0
    judged = abs(dm) >= _py_max(move_min, 6.0 * sigma * math.sqrt(2.0))
    ratio = dy / dm if judged else 1.0
    gap = abs(y1 - m1) > _py_max(state[b + C_GAP_MIN], 5.0 * sigma)
    gap_since = state[b + C_GAP]
    gap_since = (gap_since if not math.isnan(gap_since) else t_s) if gap else math.nan
    still = abs(dy) < _py_max(0.25 * move_min, 4.0 * sigma * math.sqrt(2.0))
    stuck = still and (judged or not math.isnan(gap_since))
    slow = not still and ((judged and ratio < slow_ratio) or not math.isnan(gap_since))
    stuck_since, slow_since = state[b + C_STUCK], state[b + C_SLOW]
    stuck_since = (stuck_since if not math.isnan(stuck_since) else t_s) if stuck else math.nan
    slow_since = (slow_since if not math.isnan(slow_since) else t_s) if slow else math.nan
    state[b + C_GAP], state[b + C_STUCK], state[b + C_SLOW] = gap_since, stuck_since, slow_since
    if not math.isnan(stuck_since) and t_s - stuck_since >= confirm_s:
        state[o + O_KIND], state[o + O_POSITION], state[o + O_RATE] = KIND_STUCK, y1, 0.0
        return 1
    if not math.isnan(slow_since) and t_s - slow_since >= slow_s:
        state[o + O_KIND], state[o + O_POSITION], state[o + O_RATE] = KIND_SLOW, y1, abs(dy) / window_s
        return 1
    return 0


@njit(cache=True)
def observe(state, ring, t_s, dt, c0, c1, c2, m0, m1, m2, consts):
    """One step of the three channels (elevator, throttle, span: commands ``c*``, measurements ``m*``);
    a channel whose command or measurement is not finite is skipped. ``consts``: WINDOW_S, FILTER_S,
    NOISE_S, SLOW_RATIO, CONFIRM_S, SLOW_CONFIRM_S. Returns how many channels found something (their
    ``O_*`` slots say what)."""
    w, f, n, r, cs, ss = consts[0], consts[1], consts[2], consts[3], consts[4], consts[5]
    found = 0
    for i in range(3):
        c = c0 if i == 0 else (c1 if i == 1 else c2)
        m = m0 if i == 0 else (m1 if i == 1 else m2)
        if not (math.isfinite(c) and math.isfinite(m)):
            state[B_OUT + i * N_OUT + O_KIND] = KIND_NONE
            continue
        found += _channel(state, ring, i, t_s, dt, c, m, w, f, n, r, cs, ss)
    return found
