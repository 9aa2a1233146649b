"""faster.runtime.analysis reproduces the paper's reaction tables (Tables 1, 2, 3 and 10) to the printed digits."""

from __future__ import annotations

import numpy as np
import pytest

from faster.runtime.analysis import (
    DT_CTRL_MS,
    delay,
    early_stop_s_min,
    expected_reaction_time,
    prob_faster,
    reaction_bounds,
    s_min,
    ticks_to_cover,
)

# Table 2: (model, gpu) -> {method: (TTFA ms, s_min, E[t_react] ms)}. Sync and async infer the whole
# chunk (TTFA = full latency); FASTER's TTFA is the streamed first action and its s_min is the one
# the paper reports for early stopping (an input here: see test_early_stop_s_min).
TABLE2 = {
    ("pi05", "4090"): {"sync": (80.0, 3, 170.0), "async": (80.0, 3, 130.0), "faster": (62.1, 3, 112.1)},
    ("pi05", "4060"): {"sync": (303.3, 10, 621.6), "async": (303.3, 10, 470.0), "faster": (238.6, 8, 371.9)},
    ("xvla", "4090"): {"sync": (113.7, 4, 237.2), "async": (113.7, 4, 180.4), "faster": (44.8, 2, 78.1)},
    ("xvla", "4060"): {"sync": (399.5, 12, 799.2), "async": (399.5, 12, 599.5), "faster": (129.2, 6, 229.2)},
}
# Table 2's speedup rows (async / FASTER): TTFA, s_min ("--" when equal), E[t_react].
SPEEDUP = {
    ("pi05", "4090"): ("1.29", None, "1.16"),
    ("pi05", "4060"): ("1.27", "1.25", "1.26"),
    ("xvla", "4090"): ("2.54", "2", "2.31"),
    ("xvla", "4060"): ("3.09", "2", "2.62"),
}
# Table 10: t_exec and the bounds of U(a, b).
TABLE10 = {
    ("pi05", "4090"): {"sync": (100.0, 80.0, 260.0), "async": (100.0, 80.0, 180.0), "faster": (100.0, 62.1, 162.1)},
    ("pi05", "4060"): {"sync": (333.3, 303.3, 939.9), "async": (333.3, 303.3, 636.6), "faster": (266.7, 238.6, 505.3)},
    ("xvla", "4090"): {"sync": (133.3, 113.7, 360.7), "async": (133.3, 113.7, 247.0), "faster": (66.7, 44.8, 111.5)},
    ("xvla", "4060"): {"sync": (400.0, 399.5, 1199.0), "async": (400.0, 399.5, 799.5), "faster": (200.0, 129.2, 329.2)},
}
# Table 3: P(method reacts faster than sync / than async).
TABLE3 = {
    ("pi05", "4090"): {"async": ("0.72", None), "faster": ("0.81", "0.66")},
    ("pi05", "4060"): {"async": ("0.74", None), "faster": ("0.88", "0.77")},
    ("xvla", "4090"): {"async": ("0.73", None), "faster": ("1.00", "1.00")},
    ("xvla", "4060"): {"async": ("0.75", None), "faster": ("1.00", "1.00")},
}


def one(x: float) -> str:
    return f"{x:.1f}"


@pytest.mark.parametrize("case", list(TABLE2))
def test_table2_and_table10(case):
    rows = TABLE2[case]
    for mode, (ttfa, s_paper, expected) in rows.items():
        if mode != "faster":  # sync and async: s_min = ceil(t_infer / dt_ctrl)
            assert s_min(ttfa) == s_paper
        t_exec = s_paper * DT_CTRL_MS
        exec_paper, lo, hi = TABLE10[case][mode]
        assert one(t_exec) == one(exec_paper)
        a, b = reaction_bounds(mode, ttfa, t_exec)
        assert (one(a), one(b)) == (one(lo), one(hi))
        assert one(expected_reaction_time(mode, ttfa, t_exec)) == one(expected)
    # the speedup row, from the same numbers
    ttfa_x, sx, ex = (rows["async"][0], rows["async"][1], None)
    ttfa_f, sf = rows["faster"][0], rows["faster"][1]
    ex = expected_reaction_time("async", ttfa_x, sx * DT_CTRL_MS)
    ef = expected_reaction_time("faster", ttfa_f, sf * DT_CTRL_MS)
    t_speed, s_speed, e_speed = SPEEDUP[case]
    assert f"{ttfa_x / ttfa_f:.2f}" == t_speed
    assert (None if sx == sf else f"{sx / sf:.3g}") == s_speed
    assert f"{ex / ef:.2f}" == e_speed


@pytest.mark.parametrize("case", list(TABLE3))
def test_table3_probabilities(case):
    rows = TABLE2[case]
    bounds = {m: reaction_bounds(m, ttfa, s * DT_CTRL_MS) for m, (ttfa, s, _) in rows.items()}
    for mode, (vs_sync, vs_async) in TABLE3[case].items():
        assert f"{prob_faster(bounds[mode], bounds['sync']):.2f}" == vs_sync
        if vs_async is not None:
            assert f"{prob_faster(bounds[mode], bounds['async']):.2f}" == vs_async


def test_table1_formulas_and_delay():
    t, e = 250.0, 100.0
    assert reaction_bounds("sync", t, e) == (t, 2 * t + e)
    assert expected_reaction_time("sync", t, e) == pytest.approx(1.5 * t + 0.5 * e)
    for mode in ("async", "rtc", "ttrtc", "faster"):
        assert expected_reaction_time(mode, t, e) == pytest.approx(t + 0.5 * e)
    # Appendix B: t_infer = 2.5 periods -> d = 2, s_min = 3; exact multiples do not round up
    assert (delay(2.5 * DT_CTRL_MS), s_min(2.5 * DT_CTRL_MS)) == (2, 3)
    assert (delay(3 * DT_CTRL_MS), s_min(3 * DT_CTRL_MS)) == (3, 3)
    assert s_min(0.0) == 1
    # the ticks an inference spans: ceil, exact multiples stay, an instant one spans none
    assert [ticks_to_cover(k * DT_CTRL_MS) for k in (0, 1, 2.5, 3)] == [0, 1, 3, 3]


def test_prob_faster_is_exact():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = np.sort(rng.uniform(0, 10, 2))
        b = np.sort(rng.uniform(0, 10, 2))
        x = rng.uniform(*a, 400_000)
        y = rng.uniform(*b, 400_000)
        assert prob_faster(a, b) == pytest.approx(float((x < y).mean()), abs=4e-3)
        assert prob_faster(a, b) + prob_faster(b, a) == pytest.approx(1.0, abs=1e-12)
    assert prob_faster((0, 1), (2, 3)) == 1.0 and prob_faster((2, 3), (0, 1)) == 0.0
    assert prob_faster((1, 1), (0, 2)) == pytest.approx(0.5)
    assert prob_faster((1, 1), (1, 1)) == 0.5


def test_early_stop_s_min_from_the_streamed_receive_times():
    """The 4090 rows of Table 11 (receive time of each streamed action) give Table 2's FASTER s_min:
    early stopping ends the inference once [d, d + s) are final."""
    pi05 = {1: 62.1, 2: 70.2, 3: 77.1}  # index (d = 1) -> receive time, ms
    xvla = {1: 44.8, 2: 52.0, 3: 59.6}
    assert early_stop_s_min(lambda s: pi05[1 + s - 1]) == 3
    assert early_stop_s_min(lambda s: xvla[1 + s - 1]) == 2


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown mode"):
        reaction_bounds("fast", 1.0, 1.0)
    with pytest.raises(ValueError):
        s_min(float("nan"))
    with pytest.raises(ValueError):
        s_min(1.0, 0.0)
    with pytest.raises(ValueError):
        prob_faster((2, 1), (0, 1))
    with pytest.raises(ValueError, match="no execution horizon"):
        early_stop_s_min(lambda s: 1e9, s_max=8)
