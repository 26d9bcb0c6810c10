"""Tracker stage 7: late fusion (paper Sect. 7).

Two local optimisations of Eq. 3 over X_act, one started from the database
pose X^DB and one from the last frame's pose X^last; the one with the lower
energy wins, and every parameter outside X_act comes from the inertial
lookup's pose X_S^DB.  Both starts take X_S^DB's inactive parameters before
optimising, so each hypothesis is optimised and scored exactly as it would
be output.  With ``orient`` (variant ``hdbi``) both optimisations and the
comparison use Eq. 3 plus the IMU orientation term.  The dense stage adds
starts of its own: X_S^DB before t0, and X^last with either arm of X^DB
after it (:func:`arm_starts`).
See docs/tracker_stages.md, section 7.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from common.skeleton import DOF_JOINT, DOF_TRANSLATION, INDEX, N_PARAMS, PARENTS
from common.tracker.energy import EnergyError, Observation, check_params
from common.tracker.optimize import SolveResult, Solver
from common.tracker.visibility import Visibility


def _below(root: int) -> np.ndarray:
    joints = [j for j in range(len(PARENTS)) if _descends(j, root)]
    return np.flatnonzero(np.isin(DOF_JOINT, joints) & ~DOF_TRANSLATION)


def _descends(j: int, root: int) -> bool:
    while j >= 0 and j != root:
        j = PARENTS[j]
    return j == root


# Per arm: its start's name, the parameters from the upper arm down, elbow and hand.
ARMS = tuple((f"last+{name}", _below(INDEX[f"{side}Arm"]),
               np.array([INDEX[f"{side}ForeArm"], INDEX[f"{side}Hand"]]))
              for name, side in (("larm", "Left"), ("rarm", "Right")))


@dataclass(frozen=True)
class FusionResult:
    params: np.ndarray   # (42,) the final pose
    energy: float        # Eq. 3 (+ orientation term) of the chosen hypothesis; NaN when
                         # nothing was optimised
    which: str           # "db" (from X^DB), "last" (from X^last), "inertial" (from X_S^DB:
                         # the dense stage's third start, or unsolved when nothing is seen),
                         # "last+larm" / "last+rarm" (X^last with an arm of X^DB)
    results: dict = field(default_factory=dict)  # start -> its solve
    timings: dict = field(default_factory=dict)  # ms: per start, and "total"


def fuse(x_db, x_last, x_s_db, data: Observation, visibility: Visibility,
         solver: Solver, orient=None) -> FusionResult:
    """Final pose of one frame.  ``x_last`` may be None (first frame): then only X^DB runs.

    ``visibility`` is the visibility model evaluated in X^DB (its X_act,
    C_X^M and searched surface are used for both optimisations); ``orient``
    (``energy.orientation_targets``, optional) joins both energies.
    """
    t0 = time.perf_counter()
    x_s_db = check_params(x_s_db)
    starts = {"db": check_params(x_db)}
    if x_last is not None:
        starts["last"] = check_params(x_last)
    if not isinstance(visibility, Visibility):
        raise EnergyError(f"visibility must be a Visibility, got {type(visibility).__name__}")
    active = visibility.active
    inactive = np.ones(N_PARAMS, bool)
    inactive[active] = False
    if len(active) == 0:
        return FusionResult(x_s_db.copy(), float("nan"), "inertial",
                            timings={"total": (time.perf_counter() - t0) * 1e3})
    results: dict[str, SolveResult] = {}
    timings: dict[str, float] = {}
    for name, start in starts.items():
        x0 = np.where(inactive, x_s_db, start)
        results[name] = solver.solve(x0, data, visibility, orient=orient)
        timings[name] = results[name].ms
    # Ties go to X^DB, the hypothesis that re-initialises the tracker.
    which = min(results, key=lambda k: (results[k].energy, k != "db"))
    params = np.where(inactive, x_s_db, results[which].params)
    timings["total"] = (time.perf_counter() - t0) * 1e3
    return FusionResult(params, results[which].energy, which, results, timings)


def arm_starts(x_last, x_db, joints, gate: float) -> dict[str, np.ndarray]:
    """X^last with one arm's parameters taken from X^DB, per arm whose elbow or hand
    the swap moves by more than ``gate`` (m); ``joints`` maps a pose to its joint
    positions.

    Late fusion picks a whole start, so an arm X^last carries wrongly stays wrong
    while the rest of X^DB loses: the recombination lets the database's arm win
    where it fits better, and the rest of the body keep X^last.  A start whose
    arm lies within the data term's gate of X^last's meets the same associations
    and lands where X^last's solve does, so it is left out.
    """
    x_last, x_db = check_params(x_last), check_params(x_db)
    here = joints(x_last)
    out = {}
    for name, cols, tips in ARMS:
        x = x_last.copy()
        x[cols] = x_db[cols]
        if np.linalg.norm(joints(x)[tips] - here[tips], axis=1).max() > gate:
            out[name] = x
    return out


def fuse_dense(x_db, x_last, x_s_db, image, active, solver, orient=None,
               prior=None, inertial_start: bool = False,
               extra: dict[str, np.ndarray] | None = None,
               screen: int | None = None) -> FusionResult:
    """Late fusion with the dense stage (variant ``dense``): the same two starts over
    the same X_act (``active``), the lower dense energy wins; ``image`` is
    ``DenseImage.observe``'s, ``prior`` the temporal term's predicted pose; ``solver`` a
    ``DenseSolver``, or a ``ThreadedSolver`` that solves the starts at once.  With
    ``inertial_start`` X_S^DB is a third start (before t0, when X^DB is the optical
    hit); ``extra`` names more starts (:func:`arm_starts`).  With ``screen`` (and
    X^last) an extra start gets that many iterations and goes on only if it then lies
    below X^last after as many (:func:`_screened`).  The lowest energy wins with its
    temporal term read robust (``DenseSolver.choice_energy``); the energy reported is
    the solve's own."""
    t0 = time.perf_counter()
    x_s_db = check_params(x_s_db)
    starts = {"db": check_params(x_db)}
    if x_last is not None:
        starts["last"] = check_params(x_last)
    if inertial_start:
        starts["inertial"] = x_s_db
    extra = {name: check_params(x) for name, x in (extra or {}).items()}
    screened = screen is not None and x_last is not None
    if not screened:
        starts.update(extra)
    inactive = np.ones(N_PARAMS, bool)
    inactive[active] = False
    if len(active) == 0:
        return FusionResult(x_s_db.copy(), float("nan"), "inertial",
                            timings={"total": (time.perf_counter() - t0) * 1e3})
    solved = solver.solve_each([np.where(inactive, x_s_db, x) for x in starts.values()],
                               image, active, orient, prior)
    results = dict(zip(starts, solved))
    if screened and extra:
        results.update(_screened({name: np.where(inactive, x_s_db, x)
                                  for name, x in extra.items()}, results["last"], screen,
                                 image, active, solver, orient, prior))
    timings = {name: r.ms for name, r in results.items()}
    # The choice reads the temporal term robust (DenseSolver.choice_energy).
    which = min(results, key=lambda k: (solver.choice_energy(results[k], prior), k != "db"))
    params = np.where(inactive, x_s_db, results[which].params)
    timings["total"] = (time.perf_counter() - t0) * 1e3
    return FusionResult(params, results[which].energy, which, results, timings)


def _screened(starts: dict, last, k: int, image, active, solver, orient, prior) -> dict:
    """Solve ``starts`` ``k`` iterations each; those then below ``last`` (X^last's
    solve) after as many iterations (its kept energy ``history[k]``; as started for
    k = 0) go on for the rest.  Most arm starts lose at once: the database's arm
    explains the frame worse than X^last's, and one start costs a whole solve."""
    iters = len(last.history) - 1
    first = solver.solve_each(list(starts.values()), image, active, orient, prior, n_iter=k)
    ahead = {name: r.params for name, r in zip(starts, first) if r.energy < last.history[k]}
    if not ahead or k == iters:
        return {name: r for name, r in zip(starts, first) if name in ahead}
    rest = solver.solve_each(list(ahead.values()), image, active, orient, prior,
                             n_iter=iters - k)
    return dict(zip(ahead, rest))
