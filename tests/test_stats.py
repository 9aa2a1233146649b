"""Paired confidence intervals of a score difference (the same seeds under two modes)."""

import numpy as np
import pytest

from faster.sim.rollout import bootstrap_ci, paired_bootstrap_ci


def test_pairing_removes_the_variance_the_seeds_share():
    rng = np.random.default_rng(0)
    hardness = rng.uniform(0, 1, 100)  # per seed, shared by both modes
    a = np.clip(hardness + 0.1, 0, 1)
    b = hardness
    mean, lo, hi = paired_bootstrap_ci(a, b)
    assert abs(mean - np.mean(a - b)) < 1e-12 and 0 < lo <= mean <= hi
    # unpaired, the two CIs overlap and say nothing; paired, the difference is clearly above 0
    assert bootstrap_ci(a)[0] < bootstrap_ci(b)[1]
    assert paired_bootstrap_ci(b, a)[2] < 0
    assert paired_bootstrap_ci(a, a) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="same length"):
        paired_bootstrap_ci(a, b[:-1])
