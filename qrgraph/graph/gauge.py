"""The rigid motion of the whole solution that the priors alone decide (its gauge).

Views and odometry are unchanged when every frame and landmark moves by one rigid transform
``G``; only the landmark priors (and the datum) are not. Where they hold that motion weakly,
as one map tag with a 0.1 rad orientation sigma does, Levenberg-Marquardt barely moves along
it: its damping is scaled by the views' curvature, and the error it would gain there is far
below its stopping tolerance: a map grown from one far tag can stop turned degrees off that
tag's stated orientation (``docs/accuracy.md``, "Refine on real sessions (TagSLAM)").

:func:`fit_gauge` finds ``G`` by Gauss-Newton over the prior factors only (GTSAM's own
linearization, robust weights included) and :func:`moved` applies it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Final

import gtsam
import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from collections.abc import Sequence

F64 = npt.NDArray[np.float64]

_MOVING: Final = frozenset("xlp")
"""Symbols of the variables in map: base poses, landmark poses, landmark corners in map."""


def _moved_poses(values: Any, keys: Sequence[int], G: Any) -> Any:  # noqa: ANN401
    out = gtsam.Values()
    for key in keys:
        out.insert(key, G.compose(values.atPose3(key)))
    return out


def fit_gauge(graph: Any, values: Any, factors: Sequence[int], iterations: int = 10) -> Any:  # noqa: ANN401
    """``G`` (``gtsam.Pose3``) minimizing the factors ``factors`` of ``graph`` at ``G·values``.

    Every factor must act on Pose3 variables only (landmark priors, the anchor, the datum).
    Directions the priors do not fix (a position prior alone leaves the rotation free) stay
    at the identity.
    """
    prior = [graph.at(int(n)) for n in factors]
    prior = [f for f in prior if f is not None]
    keys = sorted({int(k) for f in prior for k in f.keys()})  # noqa: SIM118 - gtsam's keys()
    G = gtsam.Pose3()
    if not keys:
        return G
    for _ in range(iterations):
        current = _moved_poses(values, keys, G)
        H, g = np.zeros((6, 6)), np.zeros(6)
        for f in prior:
            A, b = f.linearize(current).jacobian()
            J = np.zeros((A.shape[0], 6))
            for n, key in enumerate(f.keys()):
                # G' = Exp(d) G moves T = G T0 to T Exp(Ad(T^-1) d): the right-hand tangent
                J += A[:, 6 * n : 6 * n + 6] @ current.atPose3(int(key)).inverse().AdjointMap()
            H += J.T @ J
            g += J.T @ b
        scale = max(float(np.max(np.diag(H))), 1e-300)
        w, U = np.linalg.eigh(H / scale)
        keep = w > 1e-12
        step = U[:, keep] @ ((U[:, keep].T @ g) / (w[keep] * scale))
        G = gtsam.Pose3.Expmap(step).compose(G)
        if float(np.linalg.norm(step)) < 1e-10:
            break
    return G


def prior_error(graph: Any, values: Any, factors: Sequence[int]) -> float:  # noqa: ANN401
    """Total error of the factors ``factors`` of ``graph`` at ``values``."""
    total = 0.0
    for n in factors:
        f = graph.at(int(n))
        if f is not None:
            total += float(f.error(values))
    return total


def moved(values: Any, G: Any) -> Any:  # noqa: ANN401
    """``values`` with every base pose, landmark pose and map corner moved by ``G``."""
    out = gtsam.Values(values)
    for key in values.keys():  # noqa: SIM118 - gtsam.Values is no dict
        symbol = chr(gtsam.Symbol(key).chr())
        if symbol not in _MOVING:
            continue
        if symbol == "p":
            out.update(key, G.transformFrom(values.atPoint3(key)))
        else:
            out.update(key, G.compose(values.atPose3(key)))
    return out
