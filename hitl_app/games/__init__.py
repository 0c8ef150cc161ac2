"""The maths of shared control as an LQ differential game (numpy, scipy and osqp only).

- :func:`solve_nash`: the stabilising feedback Nash equilibrium of an N-player LQ game.
- :class:`RecursiveLeastSquares`, :func:`rls_update`: online estimates of feedback gains;
  :class:`DelayedGainEstimator`: the gain and reaction delay of a player who sees late;
  :class:`ChangeDetector`: when to restart it, the player having changed.
- :func:`delayed_loop_abscissa`: stability of the sampled loop with players' delays
  (:class:`DelayedLoop`: the same loop for many gains, its structure built once).
- :func:`identify_cost`: a player's cost from the gains (inverse LQ game, QP with OSQP);
  :class:`CostIdentifier`: the same for one game and player, checked once.
- :func:`global_cost`, :func:`design_automation`: the automation's cost for a global objective
  (:class:`AutomationDesigner`: the same for one game, checked once);
  :class:`EquilibriumCost`: J_g of the equilibrium of given weights, validated once.
- :func:`design_against_law`: the automation's design against the other player's linear
  law held fixed (a participant no cost explains), minimising a cost of the loop such as
  J_g on the track (:class:`LawDesign`; :func:`best_response_gain`, the family's LQR).
- :class:`PeriodicLoopCost`: the cost the sampled loop (delays and lags too) incurs over one
  period of a known periodic input, such as a pass over the track.
- :mod:`hitl_app.games.gated`: a participant with a dead band, its gated law fitted to samples
  (:func:`~hitl_app.games.gated.fit_gated_law`) and its loop's J_g over a known input
  (:class:`~hitl_app.games.gated.GatedLoopCost`).

Conventions: player order (human, automation); ``u_i = -K_i x``; ``R[i][j]`` weighs player
j's input in player i's cost.
"""

from hitl_app.games.change import ChangeDetector
from hitl_app.games.delayed import DelayedLoop, delayed_loop_abscissa, zoh
from hitl_app.games.design import (
    AutomationDesign,
    AutomationDesigner,
    EquilibriumCost,
    design_automation,
    global_cost,
)
from hitl_app.games.inverse import (
    CostEstimate,
    CostIdentifier,
    identify_cost,
    nash_condition_matrix,
)
from hitl_app.games.law import LawDesign, best_response_gain, design_against_law
from hitl_app.games.lyapunov import LyapunovOperator, solve_lyapunov
from hitl_app.games.nash import (
    NashSolution,
    closed_loop_eigenvalues,
    lqr_gain,
    nash_residual,
    solve_nash,
)
from hitl_app.games.periodic import PeriodicLoopCost
from hitl_app.games.rls import (
    DelayedGainEstimator,
    RecursiveLeastSquares,
    member_covariance,
    rival_members,
    rivals,
    rls_update,
)

__all__ = [
    "AutomationDesign",
    "AutomationDesigner",
    "ChangeDetector",
    "CostEstimate",
    "CostIdentifier",
    "DelayedGainEstimator",
    "member_covariance",
    "rival_members",
    "rivals",
    "DelayedLoop",
    "LawDesign",
    "LyapunovOperator",
    "NashSolution",
    "PeriodicLoopCost",
    "RecursiveLeastSquares",
    "best_response_gain",
    "closed_loop_eigenvalues",
    "delayed_loop_abscissa",
    "design_against_law",
    "design_automation",
    "EquilibriumCost",
    "global_cost",
    "identify_cost",
    "lqr_gain",
    "nash_condition_matrix",
    "nash_residual",
    "rls_update",
    "solve_lyapunov",
    "solve_nash",
    "zoh",
]
