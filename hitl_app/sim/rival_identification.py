"""The cost route's rival models: a rival that a cost explains takes the estimate's place.

The estimator's member in force is the (delay, lag) whose gain explains ``u_h`` best, but
other members can explain it almost as well (``rival_tolerance``: a heavy coloured remnant,
a drift of the participant's cost) with a gain twice as large, one that is the Nash gain of
no admissible cost. The samples cannot tell these models apart; that the participant is an
LQ player can. When no cost explains the model in force, the cost route tries the rivals in
turn (``rival_identification``, the closest first): the first that a cost explains (found,
identifiable, consistent, plausible) takes the estimate's place with its own delay, lag and
covariance, and the model in force becomes one of the guard's rivals (held, as no cost
explains it: the design must not raise J_g for it either). The rival's design is taken
only when the guard passes it; otherwise the verdict on the model in force stands, and the
law and model routes go on as without the rivals. The functions take the
:class:`~hitl_app.sim.controller.AdaptationProblem` for its identifier and thresholds.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

__all__ = [
    "RIVAL",
    "RIVAL_HELD",
    "by_rival",
    "identified",
    "rival_explains",
    "rival_job",
    "swap_note",
]

RIVAL = "a rival model"  # the end of an adaptation's route_why when a rival took the place
# and when a rival that a cost explains was found, but its design not taken (the verdict on
# the model in force stands): the participant is explained, as an LQ player, all the same
RIVAL_HELD = "a rival model that a cost explains, its design not taken"


def identified(problem, K_h, K_a):
    """The cost identified from (K_h, K_a), and None or the (code, reason) why no
    admissible cost explains K_h (the cost route's identification checks, in order)."""
    estimate = problem.identify([K_h, K_a])
    if not estimate.found:
        return estimate, ("identification_failed", f"identification failed: {estimate.status}")
    if estimate.identifiability < problem.min_identifiability:
        return estimate, (
            "not_identifiable",
            f"identifiability {estimate.identifiability:.2g} below"
            f" {problem.min_identifiability:.2g}",
        )
    if not estimate.residual <= problem.max_residual:
        return estimate, (
            "inconsistent_gain",
            f"the estimated gain is no Nash gain of an admissible cost (residual"
            f" {estimate.residual:.2g} above {problem.max_residual:g})",
        )
    if float(estimate.q.max()) > problem.max_weight:
        return estimate, (
            "implausible_cost",
            f"identified weight {float(estimate.q.max()):.3g} above {problem.max_weight:g}",
        )
    return estimate, None


def rival_job(problem, job, failed) -> tuple | None:
    """When no cost explains the model in force (``failed``, its (code, reason)): the job
    for the first rival model that a cost does explain, and that cost's estimate; None when
    none does (or ``rival_identification`` is off, or the job has no rival covariances).
    The rival takes the estimate's place (gain, delay, lag, covariance) and the model in
    force becomes the first of its rivals."""
    if not problem.rival_identification or len(job.rival_covariances) != len(job.rivals):
        return None
    for i, ((K_r, delay, lag), cov) in enumerate(
        zip(job.rivals, job.rival_covariances, strict=True)
    ):
        if not np.isfinite(cov).all():
            continue
        estimate, why = identified(problem, K_r, job.K_a)
        if why is not None:
            continue
        others = job.rivals[:i] + job.rivals[i + 1 :]
        covs = job.rival_covariances[:i] + job.rival_covariances[i + 1 :]
        swapped = replace(
            job,
            K_h_hat=K_r,
            delay_ticks=delay,
            lag=lag,
            covariance=cov,
            rivals=((job.K_h_hat, job.delay_ticks, job.lag), *others),
            rival_covariances=(job.covariance, *covs),
            swapped_for=failed[0],
        )
        return swapped, estimate
    return None


def by_rival(result) -> bool:
    """Whether an adaptation's cost was identified for a rival model, not the model in
    force (it says the participant may be an LQ player; not that a cost explains them)."""
    return result.route_why.endswith(RIVAL)


def rival_explains(result) -> bool:
    """Whether a rival model that a cost explains was found for an adaptation, its design
    taken or not: the fallback to the offline design, for a participant no cost explains,
    does not count it (at tuning seed 101 of the heavy remnant the fallback undid the rival's
    design ten seconds after it was taken, while the rival was still explained)."""
    return by_rival(result) or result.route_why.endswith(RIVAL_HELD)


def swap_note(job, dt: float) -> str:
    """The log's note that a rival model of the participant took the estimate's place."""
    T = -dt / math.log(job.lag) if job.lag > 0 else 0.0
    return (
        f"; for the rival model (delay {job.delay_ticks * dt:.2f} s, lag {T:.2f} s): the"
        f" model in force was {job.swapped_for}"
    )
