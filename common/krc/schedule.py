"""Drift-free cycle scheduling, pure: the wall clock is the caller's.

Cycle n starts at ``start_s + n * cycle_s``, computed from n, never by adding up sleeps, so
errors in one cycle's wake-up never shift the next one. A driver that overran a whole cycle
skips the slots it missed (counted) instead of bunching cycles together to catch up.
"""

from __future__ import annotations

import math


def deadline_schedule(start_s: float, n: int, cycle_s: float) -> float:
    """Start time (s) of cycle ``n`` (0-based): ``start_s + n * cycle_s``."""
    if cycle_s <= 0:
        raise ValueError(f"cycle_s must be positive, got {cycle_s}")
    return start_s + n * cycle_s


def next_cycle(start_s: float, cycle_s: float, last_n: int, now_s: float,
               max_start_lag_s: float) -> tuple[int, int]:
    """The next cycle to run after cycle ``last_n``, at time ``now_s``: ``(n, skipped)``.

    Normally ``n = last_n + 1``. If ``now_s`` is already more than ``max_start_lag_s`` past
    that cycle's start, the cycles whose slots have passed are skipped and ``n`` is the first
    one starting at or after ``now_s``; ``skipped`` says how many were dropped.
    """
    n = last_n + 1
    if now_s <= deadline_schedule(start_s, n, cycle_s) + max_start_lag_s:
        return n, 0
    first_future = max(n, math.ceil((now_s - start_s) / cycle_s))
    return first_future, first_future - n
