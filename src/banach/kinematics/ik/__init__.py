"""Inverse kinematics solvers (thesis Chapter 4).

A solver drives an explicit kinematics object (:mod:`.kinematics`): :class:`Functions` ``(f,
jac)`` — the pose *measured on the arm* and the Jacobian of the model the controller *knows*
(the exact one or an approximate "canonical" one) —, or :class:`ChainKinematics` for a
:class:`banach.kinematics.SerialChain` and its own analytic Jacobian. The problem is the
kinematics and a target (:class:`IKProblem`), and every solver is an iteration on the protocol
of :mod:`banach.solve` (:class:`AbstractIKSolver`, :mod:`.base`), named after its method:

==================================  ==============================================================
:class:`PseudoInverse`              (4.1) as an SVD pseudo-inverse with a stated ``rcond``
:class:`DampedLeastSquares`         (4.2) with a fixed damping μ
:class:`LevenbergMarquardt`         DLS with adaptive damping, accept/reject steps (the fast one)
:class:`FPTJacobianTranspose`       Csanádi's inversion-free Jᵀ form, (3.11)/(4.6); a
                                    fixed-point iteration (``banach.solve.Anderson`` accelerates it)
:class:`AdaptiveAbstractRotation`   approximate Jacobian + abstract rotations, (4.3)/(4.11) —
                                    **our reconstruction** (thesis: open), see the class
:class:`SigmaJacobianFree`          Jacobian-free σ form (3.12), §4.4–4.5, square tasks only
==================================  ==============================================================

``solver.solve(kinematics, q0, x_target, n_iter)`` solves one pose, ``solver.track(kinematics,
q_ini, x_targets, n_iter, ...)`` a trajectory warm-started from point to point; both are
``eqx.filter_jit``-compiled and ``vmap``-able, with the budget as data and ``tol`` (data, default
:data:`DEFAULT_TOL`, 0 = the whole budget). The loops' layout is the solver's ``execution``
strategy (:mod:`.execution`: :class:`SequentialCPU` on CPU, :class:`Plain` elsewhere).

Per point the :class:`IKReport` holds the joint values q, the measured pose x, the position and
orientation errors (:func:`pose_errors`), the residual ‖f(q) − x_target‖, the joint step of the
point and the largest inner joint step (max-abs and 2-norm), the inner iterations used, the
:class:`banach.solve.Result` status, the σ changes (σ solver), the abstract-rotation angles
(adaptive solver) and the divergence flag.

Joint limits: every solver takes ``limits="clip"`` (default ``"none"``): every iterate is
projected onto the kinematics' box ``bounds()`` (:mod:`.limits`). Global solves:
:func:`solve_with_restarts` (one pose, random starts within the limits in one batched call) and
:func:`solve_batch_with_restarts` (many poses, each restarted while unsolved) keep the first
start that converged within the limits.

Modules: :mod:`.kinematics` (the kinematics interface), :mod:`.limits` (the ``limits`` option:
joint limits enforced by projection), :mod:`.restarts` (random restarts for global solves),
:mod:`.problem` (problem, state, report, pose errors), :mod:`.base` (the solver interface,
``solve`` and ``track``), :mod:`.baselines` (pinv, DLS, LM), :mod:`.fixed_point` (the FPT
solvers, :func:`suggest_A`), :mod:`.execution` (the execution strategies), :mod:`.linalg` (the
small dense algebra of the loops).
"""

from .base import DEFAULT_TOL, AbstractIKSolver
from .baselines import DampedLeastSquares, LevenbergMarquardt, PseudoInverse
from .execution import (
    SMALL_BYTES,
    AbstractExecution,
    Plain,
    SequentialCPU,
    default_execution,
)
from .fixed_point import (
    AdaptiveAbstractRotation,
    FPTJacobianTranspose,
    SigmaJacobianFree,
    suggest_A,
)
from .kinematics import AbstractKinematics, ChainKinematics, Functions
from .limits import LIMITS, project, within_limits
from .problem import IKProblem, IKReport, IKState, orientation_error, pose_errors
from .restarts import RestartInfo, random_starts, solve_batch_with_restarts, solve_with_restarts

__all__ = [
    "DEFAULT_TOL",
    "LIMITS",
    "SMALL_BYTES",
    "AbstractExecution",
    "AbstractIKSolver",
    "AbstractKinematics",
    "AdaptiveAbstractRotation",
    "ChainKinematics",
    "DampedLeastSquares",
    "FPTJacobianTranspose",
    "Functions",
    "IKProblem",
    "IKReport",
    "IKState",
    "LevenbergMarquardt",
    "Plain",
    "PseudoInverse",
    "RestartInfo",
    "SequentialCPU",
    "SigmaJacobianFree",
    "default_execution",
    "orientation_error",
    "pose_errors",
    "project",
    "random_starts",
    "solve_batch_with_restarts",
    "solve_with_restarts",
    "suggest_A",
    "within_limits",
]
