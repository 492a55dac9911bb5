"""The constant-velocity motion prior (``--motion-prior``): which frames it links (numpy only).

For sessions, or stretches of them, without odometry. Its factors are GTSAM's own C++
white-noise-on-acceleration prior, ``WnoaMotionFactorPose3`` (added in
:func:`qrgraph.graph.build.build_graph`): every frame ``i`` the prior reaches gets a velocity
``V(i)``, the body-frame twist of ``base_link`` (rotation rad/s, then translation m/s: GTSAM's
Pose3 tangent order), so that at constant velocity ``T_map_base(t + dt) = T_map_base(t) @
Exp(dt * V)``. Each linked pair of consecutive frames ``i``, ``j`` gets one factor holding

    xi = Log(T_map_base_i^-1 @ T_map_base_j) = dt * V(i)    and    J_r(xi)^-1 V(j) = V(i)

(``J_r`` the right Jacobian of SE(3): the velocity carried along the step), with the
covariance of white acceleration noise of power spectral density ``Q`` over the stamp interval
``dt``: ``[dt^3/3 Q, dt^2/2 Q; dt^2/2 Q, dt Q]``. Through the velocities, three
consecutive frames hold the motion ``i -> j`` to the motion before it scaled by the stamp
intervals, with a noise that grows with ``dt``. A frame at the end of a linked run has one
neighbour and gets the same two-frame factor: it continues the velocity of the frames before
it (extrapolation, whose sigma grows as ``dt^1.5``).

The prior links every pair of consecutive frames that no odometry edge links, plus the one
odometry-linked pair at each end of such a run, so that the velocity where the odometry ends
is measured by the odometry's last step; frames the odometry links are otherwise left to it.
It bridges no gap longer than ``max_gap_s``, and places a camera frame that has neither a
detection nor odometry only within ``max_gap_s`` of a frame that has one (beyond, constant
velocity says nothing worth a pose): a session split by a long gap stays disconnected and is
reported as such.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from qrgraph.errors import GraphError, require_positive
from qrgraph.geometry import interpolate_T
from qrgraph.types import Finding, info, warning

if TYPE_CHECKING:
    from collections.abc import Iterable

    from qrgraph.graph.observations import Problem

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True, slots=True, kw_only=True)
class MotionPrior:
    """Noise of the constant-velocity prior: power spectral densities of white acceleration.

    ``accel_psd_m2_s3`` (m^2/s^3) is that of the linear acceleration of ``base_link`` on each
    body axis, ``angular_accel_psd_rad2_s3`` (rad^2/s^3) that of its angular acceleration. Over
    ``t`` seconds the velocity wanders by ``sqrt(psd * t)`` (1 sigma), and a pose extrapolated
    at constant velocity by ``sqrt(psd * t^3 / 3)``: with the defaults, 0.7 m/s and 0.4 m after
    1 s (1.4 rad/s and 0.8 rad), 3.7 cm after a 0.2 s frame step. They are loose, so that the
    frames that see codes follow their views: tighter values help a robot and hurt a handheld
    camera (``docs/accuracy.md``, "Refine on simulated sessions", its "Motion prior"
    paragraph).
    """

    accel_psd_m2_s3: float = 0.5
    angular_accel_psd_rad2_s3: float = 2.0
    max_gap_s: float = 1.0
    """The longest stamp interval the prior bridges, and how far it extrapolates."""

    def __post_init__(self) -> None:
        for name, value in (
            ("accel_psd_m2_s3", self.accel_psd_m2_s3),
            ("angular_accel_psd_rad2_s3", self.angular_accel_psd_rad2_s3),
            ("max_gap_s", self.max_gap_s),
        ):
            require_positive(f"motion prior {name}", value, GraphError)

    def psd_diag(self) -> F64:
        """The diagonal (6,) of ``Q`` in GTSAM's Pose3 tangent order: rotation, translation."""
        rot, trans = self.angular_accel_psd_rad2_s3, self.accel_psd_m2_s3
        return np.array([rot, rot, rot, trans, trans, trans])

    def reached(
        self,
        blank_ns: Iterable[int],
        anchors_ns: Iterable[int],
        notes: list[Finding],
        tolerance_ns: int = 0,
    ) -> list[int]:
        """The stamps of ``blank_ns`` within ``max_gap_s`` of one of ``anchors_ns``, sorted.

        ``blank_ns`` are camera frames without detections, ``anchors_ns`` the stamps of the
        frames a detection or the odometry places; how many are placed by the prior alone (more
        than ``tolerance_ns`` from an anchor, with which they would share a frame) and how many
        are out of its reach is counted in ``notes``.
        """
        blank = np.array(sorted(set(blank_ns)), dtype=np.int64)
        anchors = np.array(sorted(set(anchors_ns)), dtype=np.int64)
        if blank.size == 0:
            return []
        after = np.searchsorted(anchors, blank)
        before = anchors[np.maximum(after - 1, 0)]
        later = anchors[np.minimum(after, anchors.size - 1)]
        nearest = np.minimum(np.abs(blank - before), np.abs(later - blank))
        near = nearest <= round(self.max_gap_s * 1e9)
        alone = int(np.count_nonzero(near & (nearest > tolerance_ns)))
        if alone:
            notes.append(
                info(
                    "frames_placed_by_motion_prior",
                    f"{alone} camera frames have no detection and no odometry around them: the"
                    " motion prior places them, at constant velocity from their neighbours",
                    frames=alone,
                )
            )
        if not near.all():
            unreached = int(np.count_nonzero(~near))
            notes.append(
                warning(
                    "frames_without_pose",
                    f"{unreached} camera frames have no detection and no odometry within"
                    f" {self.max_gap_s} s (the motion prior's reach): they get no pose",
                    frames=unreached,
                )
            )
        return [int(t) for t in blank[near]]


def motion_pairs(problem: Problem) -> I64:
    """The frames ``i`` whose pair ``(i, i + 1)`` the motion prior links (none when it is off)."""
    n = problem.n_frames
    if problem.motion_prior is None or n < 2:
        return np.empty(0, dtype=np.int64)
    free = np.ones(n - 1, dtype=bool)
    for edge in problem.odometry:
        if edge.j == edge.i + 1:
            free[edge.i] = False
    linked = free.copy()
    linked[1:] |= free[:-1]  # the odometry step after a run
    linked[:-1] |= free[1:]  # and the one before it
    linked &= np.diff(problem.frame_stamps_ns) <= round(problem.motion_prior.max_gap_s * 1e9)
    return np.flatnonzero(linked).astype(np.int64)


def frames_by_motion_only(problem: Problem) -> I64:
    """Frames with no detection and no odometry pose: only the motion prior places them."""
    seen = np.zeros(problem.n_frames, dtype=bool)
    seen[problem.det_frame] = True
    if problem.T_odom_base is not None:
        seen |= np.isfinite(problem.T_odom_base[:, 0, 0])
    return np.flatnonzero(~seen).astype(np.int64)


def motion_counts(problem: Problem) -> dict[str, int]:
    """The summary's counts of the motion prior: its factors and the frames only it places."""
    if problem.motion_prior is None:
        return {"motion_prior_edges": 0, "frames_by_motion_prior": 0}
    return {
        "motion_prior_edges": int(motion_pairs(problem).size),
        "frames_by_motion_prior": int(frames_by_motion_only(problem).size),
    }


def fill_uninitialized(problem: Problem, T_map_base: F64) -> F64:
    """``T_map_base`` (F, 4, 4) with the frames initialization left out (NaN) filled in time.

    With the motion prior on, a frame between two initialized frames is interpolated at its
    stamp; one before the first or after the last is extrapolated at the velocity of the two
    nearest initialized frames (held at the nearest when there is only one). Without the
    prior, or with no initialized frame, ``T_map_base`` is returned as it is.
    """
    ok = np.isfinite(T_map_base[:, 0, 0])
    if problem.motion_prior is None or ok.all() or not ok.any():
        return T_map_base
    out = T_map_base.copy()
    known = np.flatnonzero(ok)
    t = problem.frame_stamps_ns
    after = np.searchsorted(known, np.flatnonzero(~ok))
    for i, b in zip(np.flatnonzero(~ok).tolist(), after.tolist(), strict=True):
        if 0 < b < known.size:
            lo, hi = int(known[b - 1]), int(known[b])
        elif known.size == 1:
            out[i] = T_map_base[known[0]]
            continue
        else:  # extrapolate from the two nearest on the one side
            lo, hi = (int(known[0]), int(known[1])) if b == 0 else map(int, known[-2:])
        alpha = int(t[i] - t[lo]) / int(t[hi] - t[lo])
        out[i] = interpolate_T(T_map_base[lo], T_map_base[hi], alpha)
    return out
