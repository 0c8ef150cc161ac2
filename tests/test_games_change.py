"""Change detection and the estimator's restart (games/change.py, DelayedGainEstimator.restart).

By their defining behaviour: no alarm on a player the estimate explains, an alarm within
a few samples of a change, one per refractory window, and an estimate that follows the
change in a second instead of the forgetting's several.
"""

import numpy as np
import pytest

from hitl_app.games import ChangeDetector, DelayedGainEstimator


def test_no_alarm_on_white_noise_and_one_soon_after_a_jump():
    rng = np.random.default_rng(3)
    det = ChangeDetector(10.0)
    alarms = [k for k in range(20000) if det.update(float(rng.standard_normal()))]
    assert alarms == []  # 20000 samples (13 min at 25 Hz) of a player the gain explains
    # the unexplained part grows fivefold (a new gain): declared within 12 samples
    late = [k for k in range(200) if det.update(5.0 * float(rng.standard_normal()))]
    assert late and late[0] <= 12
    # then no second alarm within the refractory 50 samples
    assert all(b - a > 50 for a, b in zip(late, late[1:], strict=False))


def test_an_outlier_restarts_at_most_once_and_nan_is_ignored():
    """A change often shows as one large sample (the reference steps, the estimate moves at
    once), so one large sample is enough: (1 - α) clip = 14.8 > 10. It counts as at most
    100 times the long-run mean square, and raises one alarm per refractory window."""
    rng = np.random.default_rng(4)
    det = ChangeDetector(10.0)
    for _ in range(2000):
        det.update(float(rng.standard_normal()))
    assert not det.update(5.0)  # a 5-sigma sample is no change (25 x, ratio +3.7)
    assert det.update(1e3) and det.alarms == 1
    assert not any(det.update(1e3 * float(rng.standard_normal())) for _ in range(50))
    assert not det.update(float("nan")) and det.alarms == 1


def test_threshold_must_exceed_the_change_free_mean():
    with pytest.raises(ValueError, match="threshold must be above 1"):
        ChangeDetector(1.0)


def _changing_player(n_samples, k_change, seed=2):
    rng = np.random.default_rng(seed)
    K1, K2 = np.array([3.0, -0.7, -1.9]), np.array([0.7, -0.4, -1.1])
    X = np.zeros((n_samples, 3))
    for k in range(1, n_samples):
        X[k] = 0.95 * X[k - 1] + 0.3 * rng.standard_normal(3)
    K = np.where(np.arange(n_samples)[:, None] < k_change, K1, K2)
    U = -np.einsum("kn,kn->k", K, X) + 0.05 * rng.standard_normal(n_samples)
    return K2, X, U


def _follow(X, U, *, restart: bool, until: int):
    bank = DelayedGainEstimator(3, 1, max_delay=3, forgetting=0.985)
    det = ChangeDetector(10.0)
    alarms = []
    for k in range(until):
        if bank.update(X[k], U[k]) and det.update(bank.unexplained) and restart:
            bank.restart()
            alarms.append(k)
    return bank.K[0], alarms


def test_a_restart_follows_the_change_in_a_second():
    K2, X, U = _changing_player(1100, 1000)
    rel = lambda K: float(np.linalg.norm(K - K2) / np.linalg.norm(K2))  # noqa: E731
    # 1 s (25 samples) after the change: the restarted estimate has the new gain, the one
    # that only forgets (lambda = 0.985, 2.7 s) is still far off
    K_restarted, alarms = _follow(X, U, restart=True, until=1025)
    K_forgetting, _ = _follow(X, U, restart=False, until=1025)
    assert alarms and 1000 <= alarms[0] <= 1003, alarms  # the change, and nothing before it
    # measured: 5 % against 152 %
    assert rel(K_restarted) < 0.1 and rel(K_forgetting) > 0.5, (
        rel(K_restarted),
        rel(K_forgetting),
    )
