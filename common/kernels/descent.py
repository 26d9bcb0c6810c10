"""Gradient descent on the generative energy over the active parameters (numba).

Conditioned gradient descent in the manner of Stoll et al. (ICCV 2011): each
parameter has its own step, grown by ``grow`` while its gradient keeps its
sign and cut by ``shrink`` when the sign flips (Rprop; on a flip that
parameter rests one iteration).  Only the gradient's sign is used: the
energy is a sum of distances, whose gradient does not vanish near the
optimum, and rotations and translations get their own step scales.
The energy may carry the optional orientation term
(:data:`common.kernels.energy.Orient`); without bones it is Eq. 3 alone.

Correspondences are found again every ``refind_every`` iterations and at
the end; the energy with fresh correspondences is known only then, so the
best of those poses is returned.  The whole loop is one kernel because an
iteration costs about 10 µs, little more than a call from Python with these
arguments.
"""
import math

import numba as nb
import numpy as np

from common.kernels.energy import energy_gradient, track


@nb.njit(cache=True, inline="always")
def limit_value(value, lo, hi, wrap):
    """value inside [lo, hi]: wrapped when the range is a full circle, else clamped."""
    if wrap:
        return lo + (value - lo) % (hi - lo)
    return min(max(value, lo), hi)


@nb.njit(cache=True)
def descend(rig, cloud, model_vertices, coarse, allowed, extrema, orient, x, active, lo, hi, wrap,
            step0, step_min, step_max, grow, shrink, n_iter, refind_every, reseed_every, work,
            history, cloud_targets, extremum_vertices):
    """Minimise the energy from x f8[P] (in/out) over the DOFs ``active`` int32[A].

    cloud, model_vertices, coarse, allowed, extrema as for
    :func:`common.kernels.energy.track`, which reseeds every
    ``reseed_every``-th re-find and at the end; orient the orientation term
    (``Orient``, no bones: off); lo/hi f8[P] limits (wrap
    bool[P]: the range is a full circle, wrap instead of clamping);
    step0/step_min/step_max f8[P] step sizes; history f8[n_iter+1] gets the
    energy of every iteration (with that iteration's correspondences).
    Returns (energy, d_model, d_image, d_orient) of the pose left in x, whose
    correspondences are left in cloud_targets int32[M] and extremum_vertices
    int32[N].
    """
    targets = np.empty(model_vertices.shape[0], np.int32)
    ext_vertices = np.empty(extrema.shape[0], np.int32)
    grad = np.zeros(x.shape[0])
    prev = np.zeros(x.shape[0])
    step = step0.copy()
    best_x = x.copy()
    best = (math.inf, math.inf, math.inf, math.inf)
    for it in range(n_iter + 1):
        fresh = it % refind_every == 0 or it == n_iter
        if fresh:
            refinds = it // refind_every
            reseed = refinds % reseed_every == 0 or it == n_iter
            track(rig, x, cloud, model_vertices, coarse, allowed, extrema, work, targets,
                  ext_vertices, it > 0, reseed)
        d_model, d_image, d_orient = energy_gradient(rig, x, cloud.points, model_vertices,
                                                     targets, ext_vertices, extrema, orient,
                                                     work, grad)
        e = d_model + d_image + d_orient
        history[it] = e
        if fresh and e < best[0]:
            best = (e, d_model, d_image, d_orient)
            best_x[:] = x
            cloud_targets[:] = targets
            extremum_vertices[:] = ext_vertices
        if it == n_iter:
            break
        for a in active:
            g = grad[a]
            if g * prev[a] > 0.0:
                step[a] = min(step[a] * grow, step_max[a])
            elif g * prev[a] < 0.0:
                step[a] = max(step[a] * shrink, step_min[a])
                g = 0.0
            prev[a] = g
            if g > 0.0:
                x[a] = limit_value(x[a] - step[a], lo[a], hi[a], wrap[a])
            elif g < 0.0:
                x[a] = limit_value(x[a] + step[a], lo[a], hi[a], wrap[a])
    x[:] = best_x
    return best
