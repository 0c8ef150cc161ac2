"""Detecting that a player's gain has changed, from what the estimate stops explaining.

A recursive least-squares estimate with forgetting ``λ`` follows a change of the player's
gain only as fast as its memory fades: at 25 Hz and ``λ = 0.985`` the samples from before
a change still weigh ``λ^(25 t)``, 16 % five seconds later, and they bias the estimate
towards the old gain all that time. The standard remedy (covariance resetting, Goodwin and
Sin, *Adaptive Filtering, Prediction and Control*, 1984, sec. 3.6; Åström and Wittenmark,
*Adaptive Control*, 2nd ed., sec. 11.5) is to detect the change and restart the covariance,
so that the samples after it decide the estimate at once.

The detector watches ``s_k = u_k + K f_k``, what the gain in force does not explain of the
sample (``f_k`` the regressor of the member in force, before the sample is folded in), and
compares a short exponentially weighted mean of ``s_k^2`` with its long-run mean square::

    ν_k = α ν_{k-1} + (1 - α) min(s_k^2 / v_{k-1}, clip)   (α = e^(-1 / window), in samples)
    v_k = μ v_{k-1} + (1 - μ) s_k^2                         (not after an alarm)

A change is declared when ``ν_k`` exceeds ``threshold`` (for a player the estimate explains,
``ν`` stays near 1), at most once per ``refractory`` samples. The long-run mean ``v`` is
not updated by the sample that raises the alarm, so a change does not become the new normal.
Each sample counts at most ``clip`` (100): one sample of 8 standard deviations or more
raises an alarm, since a change of a player who tracks a stepped reference often shows as
one such sample (the estimate moves at once, the next samples are explained again); a
restart that was not needed costs a second of a wider confidence set.
"""

from __future__ import annotations

import math

__all__ = ["ChangeDetector"]


class ChangeDetector:
    """Declares a change when the unexplained part of the input jumps (module docstring).

    Parameters
    ----------
    threshold : float
        The short mean of ``s^2`` over its long-run mean that declares a change (> 1).
    window : float
        The short mean's time constant, in samples (``α = e^(-1/window)``).
    refractory : int
        Samples after an alarm during which no new one is raised.
    long_forgetting : float
        ``μ`` of the long-run mean square, in (0, 1).
    clip : float
        Each sample's normalised ``s^2`` counts at most this much.
    """

    def __init__(
        self,
        threshold: float,
        *,
        window: float = 6.0,
        refractory: int = 50,
        long_forgetting: float = 0.99,
        clip: float = 100.0,
    ) -> None:
        if not threshold > 1.0:
            raise ValueError(
                f"threshold must be above 1 (the mean of a change-free ratio), got {threshold}"
            )
        if not (window > 0 and refractory >= 0 and 0.0 < long_forgetting < 1.0 and clip > 0):
            raise ValueError(
                "window and clip must be positive, refractory >= 0, long_forgetting in (0, 1)"
            )
        self.threshold = float(threshold)
        self.alpha = math.exp(-1.0 / float(window))
        self.refractory = int(refractory)
        self.mu = float(long_forgetting)
        self.clip = float(clip)
        self.window = float(window)
        self.ratio = 0.0  # ν, the short mean of s^2 / v
        self._v = 0.0  # v, the long-run mean square of s
        self._n = 0  # samples in v
        self._since = 0  # samples since the last alarm (or the start)
        self.alarms = 0

    def update(self, s: float) -> bool:
        """Fold in one sample's unexplained input ``s``; True when it declares a change.
        A non-finite ``s`` is ignored. The first ``refractory`` samples only warm up (an
        estimate's start-up errors are no normal to compare with); ``v`` is then a plain
        running mean until it has ``1 / (1 - μ)`` samples."""
        if not math.isfinite(s):
            return False
        s2 = s * s
        self._since += 1
        if self._n == 0 and self._since <= self.refractory:
            return False
        if self._n >= 2 * self.window:
            a = self.alpha
            self.ratio = a * self.ratio + (1.0 - a) * min(s2 / max(self._v, 1e-300), self.clip)
            if self.ratio > self.threshold and self._since > self.refractory:
                self._since = 0
                self.ratio = 0.0
                self.alarms += 1
                return True
        self._n += 1
        mu = min(self.mu, 1.0 - 1.0 / self._n)
        self._v = mu * self._v + (1.0 - mu) * s2
        return False
