"""The graph's variable keys and the GTSAM helpers that every graph module shares.

Keys are ``gtsam.symbol(letter, index)``; :mod:`qrgraph.graph.build` lists what each holds.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

import gtsam
import numpy as np
import numpy.typing as npt

from qrgraph.graph.camera import calibration_kind

if TYPE_CHECKING:
    from qrgraph.types import CameraCalibration

F64 = npt.NDArray[np.float64]

Loss = Literal["huber", "cauchy", "none"]


def X(i: int) -> int:
    """Key of the base pose of frame ``i``."""
    return int(gtsam.symbol("x", i))


def L(j: int) -> int:
    """Key of the pose of landmark ``j``."""
    return int(gtsam.symbol("l", j))


def P(j: int, k: int) -> int:
    """Key of corner ``k`` of landmark ``j`` in map."""
    return int(gtsam.symbol("p", 4 * j + k))


def Q(j: int, k: int) -> int:
    """Key of corner ``k`` of landmark ``j`` in the landmark frame."""
    return int(gtsam.symbol("q", 4 * j + k))


def S(j: int) -> int:
    """Key of the size of landmark ``j``."""
    return int(gtsam.symbol("s", j))


def V(i: int) -> int:
    """Key of the velocity (body-frame twist) of frame ``i``."""
    return int(gtsam.symbol("v", i))


def G() -> int:
    """Key of the level plane the base moves in, with ``--planar`` (Pose3)."""
    return int(gtsam.symbol("g", 0))


def C(c: int) -> int:
    """Key of the calibration of camera ``c`` (sorted camera names)."""
    return int(gtsam.symbol("c", c))


def E(c: int) -> int:
    """Key of ``T_base_cam`` of camera ``c`` (sorted camera names)."""
    return int(gtsam.symbol("e", c))


def pose3(T: F64) -> Any:  # noqa: ANN401 - gtsam has no stubs
    """``gtsam.Pose3`` of a 4x4 matrix."""
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def gtsam_calibration(calibration: CameraCalibration) -> Any:  # noqa: ANN401
    """The GTSAM calibration object of a camera (see :func:`calibration_kind`)."""
    K = calibration.K
    d = np.zeros(8)
    d[: min(8, calibration.D.size)] = calibration.D[:8]
    kind = calibration_kind(calibration)
    if kind == "fisheye":
        return gtsam.Cal3Fisheye(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2], *d[:4])
    if kind == "ds2":
        return gtsam.Cal3DS2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2], d[0], d[1], d[2], d[3])
    return gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])


def robust(base: Any, loss: Loss, k: float) -> Any:  # noqa: ANN401
    """``base`` wrapped in the robust ``loss`` (Huber or Cauchy, threshold ``k``), or as it is."""
    if loss == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)
    if loss == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), base)
    return base
