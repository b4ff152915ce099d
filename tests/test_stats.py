"""Paired statistics of matched runs: exact McNemar and Newcombe's paired interval."""

import numpy as np
import pytest


def test_mcnemar_and_paired_interval():
    from scipy.stats import binomtest

    from vlashield.stats import mcnemar_exact, paired_difference_interval

    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(9, 1) == pytest.approx(binomtest(1, 10, 0.5).pvalue)
    assert mcnemar_exact(9, 1) < 0.05 < mcnemar_exact(6, 2)
    lo, hi = paired_difference_interval(30, 5, 2, 13)
    assert lo < 3 / 50 < hi
    lo, hi = paired_difference_interval(24, 0, 0, 26)  # no discordant pair: still an interval
    assert lo < -0.02 and hi > 0.02 and lo == pytest.approx(-hi)
    # coverage of the paired interval at its nominal rate on simulated correlated pairs
    rng = np.random.default_rng(0)
    covered = 0
    for _ in range(400):
        base = rng.uniform(size=40) < 0.6
        shield = np.where(rng.uniform(size=40) < 0.8, base, rng.uniform(size=40) < 0.7)
        both, r = int((base & shield).sum()), int((shield & ~base).sum())
        h, n = int((base & ~shield).sum()), int((~base & ~shield).sum())
        lo, hi = paired_difference_interval(both, r, h, n)
        truth = (0.8 * 0.6 + 0.2 * 0.7) - 0.6
        covered += lo <= truth <= hi
    assert 0.91 <= covered / 400 <= 0.99


def test_paired_outcomes_count_pairs_pool_blocks_and_give_the_paired_figures():
    from vlashield.stats import PairedOutcomes, mcnemar_exact, paired_difference_interval

    pairs = [(True, True)] * 30 + [(False, True)] * 5 + [(True, False)] * 2 + [(False, False)] * 13
    c = PairedOutcomes.of(pairs)  # (base success, treated success)
    assert (c.both, c.rescues, c.harms, c.neither, c.n) == (30, 5, 2, 13, 50)
    assert (c.base_sr, c.treated_sr, c.delta) == (32 / 50, 35 / 50, 3 / 50)
    assert c.delta_ci95() == list(paired_difference_interval(30, 5, 2, 13))
    assert c.p_value() == mcnemar_exact(5, 2)
    pooled = c + PairedOutcomes.of([(False, True), (True, True)])
    assert (pooled.both, pooled.rescues, pooled.n) == (31, 6, 52)
    assert sum([c, c], PairedOutcomes()) == PairedOutcomes(60, 10, 4, 26)
