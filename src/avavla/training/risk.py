"""Risk-controlled choice of the exit threshold (Learn then Test, Angelopoulos et al. 2021).

Beyond the paper (docs/architecture.md, section 2, Stage 4): instead of picking tau by eye from the sweep, each
candidate tau_j is a null hypothesis H_j: R(tau_j) > delta, where R(tau) is the probability that
the early-exited action chunk differs from the full-depth one by more than epsilon. H_j is tested
with the exact binomial p-value of its held-out error count. Fixed-sequence testing from the most
conservative tau (the highest: exits latest) towards looser ones controls the family-wise error
at alpha without any correction, so with probability >= 1 - alpha every rejected H_j is false
and the loosest rejected tau has R <= delta (LTT paper, Proposition 3 / fixed-sequence test).

The binomial model assumes i.i.d. held-out samples. Frames of one episode are correlated, so the
effective sample size is smaller than the frame count; held-out *episodes* at least keep the test
independent of what the gate was trained on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np


def _log_binom_pmf(i: int, n: int, p: float) -> float:
    return math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * math.log(p) + (n - i) * math.log1p(-p)


def binomial_cdf(k: int, n: int, p: float) -> float:
    """P(Binom(n, p) <= k), summed in log space (no scipy: it is not a dependency of the package)."""
    if n < 0 or not 0.0 <= p <= 1.0:
        raise ValueError(f"need n >= 0 and 0 <= p <= 1, got n={n}, p={p}")
    if k < 0:
        return 0.0
    if k >= n or p == 0.0:
        return 1.0
    if p == 1.0:
        return 0.0
    logs = [_log_binom_pmf(i, n, p) for i in range(k + 1)]
    top = max(logs)  # log-sum-exp: terms like 0.9**5000 underflow a direct sum
    return min(1.0, math.exp(top) * math.fsum(math.exp(x - top) for x in logs))


def binomial_upper_p_value(n_errors: int, n: int, delta: float) -> float:
    """p-value of H0: risk > delta given n_errors in n samples, i.e. P(Binom(n, delta) <= n_errors).

    Under H0 the true risk r > delta and P(Binom(n, r) <= n_errors) <= P(Binom(n, delta) <= n_errors),
    so this is a valid (super-uniform) p-value; small values reject H0.
    """
    if not 0 <= n_errors <= n:
        raise ValueError(f"need 0 <= n_errors <= n, got n_errors={n_errors}, n={n}")
    return binomial_cdf(n_errors, n, delta)


def binomial_upper_bound(n_errors: int, n: int, alpha: float) -> float:
    """Clopper-Pearson upper confidence bound: the largest risk r with P(Binom(n, r) <= n_errors) >= alpha."""
    if n == 0 or n_errors >= n:
        return 1.0
    lo, hi = n_errors / n, 1.0
    for _ in range(60):  # the CDF decreases in r; 60 halvings reach float precision
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if binomial_cdf(n_errors, n, mid) >= alpha else (lo, mid)
    return hi


def select_tau(
    taus: Sequence[float], errors_per_tau: Mapping[float, np.ndarray], delta: float, alpha: float
) -> tuple[float | None, list[dict]]:
    """Fixed-sequence LTT over taus from the highest down: (loosest tau that passed or None, table).

    errors_per_tau[tau] is a bool array over held-out samples (True: the exit at tau deviated from
    full depth by more than epsilon). The table has one row per tau in testing order: n, n_errors,
    risk, p_value, tested (False after the first failure), rejected (H0 rejected: tau is safe).
    """
    if not 0.0 < delta < 1.0 or not 0.0 < alpha < 1.0:
        raise ValueError(f"need 0 < delta < 1 and 0 < alpha < 1, got delta={delta}, alpha={alpha}")
    chosen, testing, table = None, True, []
    for tau in sorted(taus, reverse=True):
        errors = np.asarray(errors_per_tau[tau], dtype=bool)
        n, k = int(errors.size), int(errors.sum())
        p = binomial_upper_p_value(k, n, delta) if n else 1.0
        rejected = testing and p <= alpha
        table.append(
            {
                "tau": float(tau),
                "n": n,
                "n_errors": k,
                "risk": k / n if n else None,
                "p_value": p,
                "tested": testing,
                "rejected": rejected,
            }
        )
        if rejected:
            chosen = float(tau)
        testing = rejected  # the first non-rejection ends the sequence: later taus are not tested
    return chosen, table
