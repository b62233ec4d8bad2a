"""The emulated KUKA controller's rules (common.krc), with time injected: no clocks, no I/O."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.errors import ConfigError
from common.krc import (
    KrcConfig,
    KrcController,
    Verdict,
    deadline_schedule,
    lag_gain,
    next_cycle,
)

CYCLE_S = 0.012
QUIET = {"noise_mm": 0.0, "noise_deg": 0.0}
ZERO = [0.0] * 6


def make(**overrides) -> KrcController:
    return KrcController(KrcConfig(**{**QUIET, **overrides}))


def run_cycle(krc: KrcController, rkorr=None, *, ipoc=None, at_s=0.001):
    """One cycle at simulated time (ipoc - 1) * cycle; returns (state, verdict, result)."""
    start_s = krc.ipoc * krc.config.cycle_s
    state = krc.start_cycle(start_s)
    verdict = None
    if rkorr is not None:
        verdict = krc.submit_correction(state.ipoc if ipoc is None else ipoc, rkorr,
                                        start_s + at_s)
    result = krc.end_cycle(start_s + krc.config.cycle_s)
    return state, verdict, result


def x_step(mm: float) -> list[float]:
    return [mm, 0.0, 0.0, 0.0, 0.0, 0.0]


# -- the cycle ----------------------------------------------------------------------------------

def test_ipoc_rises_by_one_per_cycle_from_one():
    krc = make()
    ipocs = [run_cycle(krc)[0].ipoc for _ in range(5)]
    assert ipocs == [1, 2, 3, 4, 5]


def test_accepted_correction_moves_rsol_in_the_next_state():
    krc = make()
    state, verdict, _ = run_cycle(krc, x_step(1.5))
    assert verdict is Verdict.ACCEPTED
    nxt = krc.start_cycle(krc.ipoc * CYCLE_S)
    assert nxt.rsol_mm_deg[0] == pytest.approx(state.rsol_mm_deg[0] + 1.5)
    assert nxt.counters.accepted == 1


def test_correction_after_the_deadline_is_rejected_and_the_cycle_is_late():
    krc = make(deadline_s=0.010)
    run_cycle(krc, x_step(1.0))  # activates sensor-guided motion
    state, verdict, result = run_cycle(krc, x_step(1.0), at_s=0.0105)
    assert verdict is Verdict.PAST_DEADLINE
    assert result.late and result.applied_mm_deg == tuple(ZERO)
    after = krc.state()
    assert after.rsol_mm_deg[0] == pytest.approx(state.rsol_mm_deg[0])
    assert after.counters.rejected_late == 1 and after.delay == 1


def test_correction_exactly_at_the_deadline_is_accepted():
    krc = make(deadline_s=0.010)
    _, verdict, _ = run_cycle(krc, x_step(1.0), at_s=0.010)
    assert verdict is Verdict.ACCEPTED


def test_end_cycle_before_the_deadline_is_an_error():
    krc = make()
    krc.start_cycle(0.0)
    with pytest.raises(ValueError, match="before the deadline"):
        krc.end_cycle(0.005)


def test_call_order_is_enforced():
    krc = make()
    with pytest.raises(ValueError, match="start_cycle"):
        krc.submit_correction(1, ZERO, 0.0)
    krc.start_cycle(0.0)
    with pytest.raises(ValueError, match="end_cycle"):
        krc.start_cycle(0.012)


# -- late counting --------------------------------------------------------------------------------

def test_missing_corrections_are_not_late_before_sensor_guided_motion():
    krc = make(max_late=3)
    for _ in range(20):
        _, _, result = run_cycle(krc)
        assert not result.late
    state = krc.state()
    assert state.status == "running" and state.delay == 0 and not state.active


def test_late_counting_starts_with_the_first_correction():
    krc = make()
    run_cycle(krc, x_step(0.5))
    assert krc.state().active
    results = [run_cycle(krc)[2] for _ in range(4)]
    assert all(r.late for r in results)
    assert krc.state().delay == 4 and krc.state().counters.consecutive_late == 4


def test_start_command_activates_late_counting_without_a_correction():
    krc = make()
    krc.start_motion()
    assert run_cycle(krc)[2].late
    assert krc.state().delay == 1


def test_late_cycle_applies_no_correction_and_holds_rsol():
    krc = make()
    run_cycle(krc, x_step(2.0))
    before = krc.state().rsol_mm_deg
    _, _, result = run_cycle(krc)
    assert result.late and result.applied_mm_deg == tuple(ZERO)
    assert krc.state().rsol_mm_deg == before


def test_more_than_max_late_stops_with_a_reason():
    krc = make(max_late=5)
    run_cycle(krc, x_step(0.1))
    for _ in range(5):
        run_cycle(krc)
    assert krc.state().status == "running" and krc.state().delay == 5
    run_cycle(krc)
    state = krc.state()
    assert state.status == "stopped"
    assert state.stop_reason == "RSI stopped: 6 late corrections (limit 5)"


def test_late_counter_is_cumulative_not_reset_by_a_good_cycle():
    krc = make(max_late=100)
    run_cycle(krc, x_step(0.1))
    run_cycle(krc)
    run_cycle(krc, x_step(0.1))
    run_cycle(krc)
    counters = krc.state().counters
    assert counters.late == 2 and counters.consecutive_late == 1


def test_stopped_controller_ignores_corrections_and_stops_counting():
    krc = make(max_late=0)
    run_cycle(krc, x_step(0.1))
    run_cycle(krc)  # 1 late > 0: stopped
    rsol = krc.state().rsol_mm_deg
    _, verdict, result = run_cycle(krc, x_step(1.0))
    assert verdict is Verdict.STOPPED and not result.late
    state = krc.state()
    assert state.rsol_mm_deg == rsol and state.counters.ignored_stopped == 1
    assert state.delay == 1


def test_enable_after_a_stop_resets_delay_and_keeps_the_pose():
    krc = make(max_late=0)
    run_cycle(krc, x_step(3.0))
    run_cycle(krc)
    stopped = krc.state()
    assert stopped.status == "stopped"
    with pytest.raises(ValueError, match="enable"):
        krc.start_motion()
    krc.enable()
    state = krc.state()
    assert state.status == "running" and state.stop_reason == "" and state.delay == 0
    assert state.rsol_mm_deg == stopped.rsol_mm_deg and not state.active
    assert state.counters.late_total == 1
    _, verdict, _ = run_cycle(krc, x_step(1.0))
    assert verdict is Verdict.ACCEPTED
    assert krc.state().rsol_mm_deg[0] == pytest.approx(stopped.rsol_mm_deg[0] + 1.0)


def test_enable_while_running_starts_a_new_delay_count():
    """A new sensor-guided motion (the next RSI_ON) counts late cycles from zero again."""
    krc = make(max_late=5)
    run_cycle(krc, x_step(0.1))
    run_cycle(krc)
    run_cycle(krc)
    assert krc.state().delay == 2 and krc.state().status == "running"
    krc.enable()
    state = krc.state()
    assert state.delay == 0 and state.status == "running" and state.counters.late_total == 2


def test_explicit_stop_keeps_the_first_reason():
    krc = make()
    krc.stop("shutdown: SIGTERM")
    krc.stop("something else")
    assert krc.state().stop_reason == "shutdown: SIGTERM"
    krc.stop("final", replace=True)
    assert krc.state().stop_reason == "final"


# -- rejected corrections -----------------------------------------------------------------------

@pytest.mark.parametrize("bad", [
    [math.nan, 0, 0, 0, 0, 0], [0, 0, math.inf, 0, 0, 0], [0, 0, 0, 0, 0, -math.inf],
    [1.0] * 5, [1.0] * 7, [[1.0] * 6], "garbage", {"x": 1.0}, [0, 0, "x", 0, 0, 0],
])
def test_bad_values_are_rejected_counted_and_never_applied(bad):
    krc = make()
    state, verdict, _ = run_cycle(krc, bad)
    assert verdict is Verdict.BAD_VALUE
    after = krc.state()
    assert after.counters.rejected_value == 1 and after.counters.accepted == 0
    assert after.rsol_mm_deg == state.rsol_mm_deg and not after.active


@pytest.mark.parametrize(("offset", "expected"), [(-1, Verdict.STALE_IPOC),
                                                  (+1, Verdict.FUTURE_IPOC),
                                                  (-1000, Verdict.STALE_IPOC)])
def test_wrong_ipoc_is_rejected_counted_and_never_applied(offset, expected):
    krc = make()
    run_cycle(krc)
    state = krc.start_cycle(krc.ipoc * CYCLE_S)
    verdict = krc.submit_correction(state.ipoc + offset, x_step(1.0), state.start_s)
    krc.end_cycle(state.start_s + CYCLE_S)
    assert verdict is expected
    after = krc.state()
    assert after.counters.rejected_ipoc == 1 and after.rsol_mm_deg == state.rsol_mm_deg


def test_non_integer_ipoc_is_rejected():
    krc = make()
    state = krc.start_cycle(0.0)
    assert krc.submit_correction(True, ZERO, 0.0) is Verdict.STALE_IPOC
    assert krc.submit_correction(1.0, ZERO, 0.0) is Verdict.STALE_IPOC
    assert krc.state().counters.rejected_ipoc == 2 and state.ipoc == 1


def test_a_second_correction_for_the_same_cycle_is_rejected():
    krc = make()
    state = krc.start_cycle(0.0)
    assert krc.submit_correction(state.ipoc, x_step(1.0), 0.001) is Verdict.ACCEPTED
    assert krc.submit_correction(state.ipoc, x_step(2.0), 0.002) is Verdict.DUPLICATE
    krc.end_cycle(CYCLE_S)
    assert krc.state().rsol_mm_deg[0] == pytest.approx(state.rsol_mm_deg[0] + 1.0)


# -- limits ---------------------------------------------------------------------------------------

def test_step_is_clamped_per_axis_and_counted():
    krc = make(max_step_mm=4.0, max_step_deg=0.3)
    _, verdict, result = run_cycle(krc, [10.0, -1.0, -7.0, 0.5, -0.1, -2.0])
    assert verdict is Verdict.CLAMPED
    assert result.applied_mm_deg == pytest.approx((4.0, -1.0, -4.0, 0.3, -0.1, -0.3))
    counters = krc.state().counters
    assert counters.clamped == 1 and counters.accepted == 1


def test_crossing_the_envelope_stops_with_a_reason_and_is_not_applied():
    krc = make(envelope_mm=10.0, max_step_mm=4.0)
    for _ in range(2):
        run_cycle(krc, x_step(4.0))  # 8 mm accumulated
    rsol = krc.state().rsol_mm_deg
    _, verdict, _ = run_cycle(krc, x_step(2.5))  # 10.5 mm > 10 mm
    assert verdict is Verdict.ENVELOPE
    state = krc.state()
    assert state.status == "stopped"
    assert state.stop_reason == "envelope exceeded: X +10.5 mm > 10 mm"
    assert state.rsol_mm_deg == rsol


def test_envelope_on_an_angle_wraps_across_180_deg():
    krc = make(envelope_deg=1.0, max_step_deg=0.3, start_pose_mm_deg=[0, 0, 0, 0, 0, 179.5])
    for _ in range(3):
        run_cycle(krc, [0, 0, 0, 0, 0, 0.3])  # C goes 179.5 -> -179.6 (wrapped), total 0.9
    assert krc.state().status == "running"
    assert krc.state().rsol_mm_deg[5] == pytest.approx(-179.6)
    run_cycle(krc, [0, 0, 0, 0, 0, 0.3])
    assert krc.state().stop_reason == "envelope exceeded: C +1.2 deg > 1 deg"


def test_envelope_allows_moving_back_inside():
    krc = make(envelope_mm=5.0, max_step_mm=4.0)
    run_cycle(krc, x_step(4.0))
    _, verdict, _ = run_cycle(krc, x_step(-4.0))
    assert verdict is Verdict.ACCEPTED and krc.state().status == "running"


# -- the arm's response ---------------------------------------------------------------------------

def test_rist_follows_rsol_after_the_transport_delay_through_the_lag():
    krc = make(transport_delay_cycles=1, lag_tau_s=0.024)
    start_x = krc.state().rist_mm_deg[0]
    run_cycle(krc, x_step(1.0))  # cycle 1: correction accepted, RSol += 1 at its end
    xs = [run_cycle(krc)[0].rist_mm_deg[0] - start_x for _ in range(4)]
    alpha = lag_gain(CYCLE_S, 0.024)
    # state of cycle 2: RSol moved, the arm has not; cycle 3: still the transport delay
    # (the arm follows the RSol of one cycle ago); then the lag: 1 - (1 - alpha)^k.
    assert xs[0] == 0.0
    assert xs[1] == pytest.approx(alpha)
    assert xs[2] == pytest.approx(1 - (1 - alpha) ** 2)
    assert xs[3] == pytest.approx(1 - (1 - alpha) ** 3)


def test_rist_converges_to_rsol():
    krc = make(lag_tau_s=0.024)
    run_cycle(krc, [1.0, -2.0, 0.5, 0.2, -0.1, 0.3])
    for _ in range(60):
        run_cycle(krc)
    state = krc.state()
    assert state.rist_mm_deg == pytest.approx(state.rsol_mm_deg, abs=1e-6)


def test_zero_lag_and_zero_delay_follows_at_once():
    krc = make(lag_tau_s=0.0, transport_delay_cycles=0)
    run_cycle(krc, x_step(1.0))
    state = krc.start_cycle(krc.ipoc * CYCLE_S)
    assert state.rist_mm_deg == pytest.approx(state.rsol_mm_deg)


def test_repeatability_noise_has_the_configured_spread_and_no_bias():
    krc = KrcController(KrcConfig(noise_mm=0.01, noise_deg=0.0005, seed=7,
                                  start_pose_mm_deg=[1500, 0, 1200, 0, 0, 90]))
    rist = np.array([run_cycle(krc)[0].rist_mm_deg for _ in range(4000)])
    err = rist - np.array([1500, 0, 1200, 0, 0, 90])
    sd = err.std(axis=0)
    assert sd[:3] == pytest.approx([0.01] * 3, rel=0.08)
    assert sd[3:] == pytest.approx([0.0005] * 3, rel=0.08)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * sd / math.sqrt(len(err)))
    assert np.all(krc.state().rsol_mm_deg == np.array([1500, 0, 1200, 0, 0, 90]))


def _trajectory(seed: int) -> list[tuple[float, ...]]:
    krc = KrcController(KrcConfig(seed=seed))
    rng = np.random.default_rng(99)
    out = []
    for _ in range(50):
        state, _, _ = run_cycle(krc, rng.normal(0, 1, 6) if rng.random() < 0.7 else None)
        out.append(state.rist_mm_deg + state.rsol_mm_deg)
    return out


def test_same_seed_same_result_other_seed_other_noise():
    assert _trajectory(3) == _trajectory(3)
    assert _trajectory(3) != _trajectory(4)


# -- configuration --------------------------------------------------------------------------------

def test_config_defaults_follow_rsi():
    cfg = KrcConfig()
    assert (cfg.cycle_s, cfg.max_late) == (0.012, 100)
    assert 0 < cfg.deadline_s < cfg.cycle_s


def test_config_from_mapping_converts_and_keeps_defaults():
    cfg = KrcConfig.from_mapping({"max_late": 7, "cycle_s": 1, "start_pose_mm_deg":
                                  [1, 2, 3, 4, 5, 6]})
    assert cfg.max_late == 7 and cfg.cycle_s == 1.0 and isinstance(cfg.cycle_s, float)
    assert cfg.start_pose_mm_deg == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert cfg.max_step_mm == KrcConfig().max_step_mm


@pytest.mark.parametrize(("table", "match"), [
    ({"max_lat": 3}, r"robot\.max_lat: unknown key"),
    ({"max_late": -1}, r"robot\.max_late = -1"),
    ({"max_late": 2.5}, r"robot\.max_late = 2.5: must be an integer"),
    ({"cycle_s": "fast"}, r"robot\.cycle_s = 'fast': must be a number"),
    ({"cycle_s": 0.0}, r"robot\.cycle_s"),
    ({"deadline_s": 0.02}, r"robot\.deadline_s = 0.02: must be less than robot\.cycle_s"),
    ({"start_pose_mm_deg": [1, 2, 3]}, r"robot\.start_pose_mm_deg"),
    ({"start_pose_mm_deg": [1, 2, 3, 4, 5, math.nan]}, r"robot\.start_pose_mm_deg"),
    ({"noise_mm": -0.1}, r"robot\.noise_mm"),
    ({"seed": True}, r"robot\.seed"),
])
def test_bad_config_names_the_key(table, match):
    with pytest.raises(ConfigError, match=match):
        KrcConfig.from_mapping(table)


def test_config_prefix_names_the_table():
    with pytest.raises(ConfigError, match=r"cell\.robot\.max_late"):
        KrcConfig.from_mapping({"max_late": -3}, prefix="cell.robot")


# -- the drift-free schedule ----------------------------------------------------------------------

def test_schedule_is_computed_not_accumulated():
    starts = [deadline_schedule(100.0, n, CYCLE_S) for n in range(0, 100001, 25000)]
    assert starts == [100.0 + n * CYCLE_S for n in range(0, 100001, 25000)]
    assert deadline_schedule(100.0, 100000, CYCLE_S) == pytest.approx(1300.0, abs=1e-9)


def test_next_cycle_on_time_and_slightly_late_runs_the_next_slot():
    assert next_cycle(0.0, CYCLE_S, 4, now_s=0.055, max_start_lag_s=0.006) == (5, 0)
    assert next_cycle(0.0, CYCLE_S, 4, now_s=0.0659, max_start_lag_s=0.006) == (5, 0)


def test_next_cycle_skips_and_counts_missed_slots():
    # after cycle 4 (slot 0.048), woken at 0.1: slots 5..8 (0.060..0.096) have passed
    assert next_cycle(0.0, CYCLE_S, 4, now_s=0.1, max_start_lag_s=0.006) == (9, 4)


def test_schedule_rejects_a_bad_cycle():
    with pytest.raises(ValueError, match="cycle_s"):
        deadline_schedule(0.0, 1, 0.0)
