"""The defaults that the CLI's help texts state, read from the records that hold them.

Each default has one source: the field of the record the library runs with
(:class:`~qrgraph.graph.observations.OdometryNoise`, :class:`~qrgraph.graph.motion.MotionPrior`,
:class:`~qrgraph.graph.selfcal.SelfCalSettings`, ...). The parser leaves those flags at None, the
commands then leave the record's default in place, and the help texts name the values as
``{key}`` fields that :mod:`qrgraph.cli` fills in from :func:`help_defaults` only when help is
printed: the records' modules import gtsam, which ``qrgraph --help`` must not.
"""

from __future__ import annotations

import inspect
import math


def _number(value: float) -> str:
    """A default as the help text prints it: ``0.002``, ``5``, ``0.1``."""
    return f"{value:g}"


def help_defaults() -> dict[str, str]:
    """The values of the ``{key}`` fields of the help texts, formatted."""
    from qrgraph.api.evaluate import evaluate  # noqa: PLC0415
    from qrgraph.api.records import RefineOptions  # noqa: PLC0415
    from qrgraph.evaluation.health import AuditSettings  # noqa: PLC0415
    from qrgraph.graph.motion import MotionPrior  # noqa: PLC0415
    from qrgraph.graph.observations import OdometryNoise  # noqa: PLC0415
    from qrgraph.graph.selfcal import SelfCalSettings  # noqa: PLC0415
    from qrgraph.graph.timeoffset import TimeOffsetSettings  # noqa: PLC0415

    options = RefineOptions()
    noise = OdometryNoise()
    motion = MotionPrior()
    selfcal = SelfCalSettings()
    audit = AuditSettings()
    evaluated = inspect.signature(evaluate).parameters
    return {
        "loss": options.loss,
        "odom_association": options.odom_association,
        "motion_prior_mode": options.motion_prior_mode,
        "odom_translation_floor_m": _number(noise.translation_floor_m),
        "odom_translation_pct": _number(100 * noise.translation_fraction),
        "odom_rotation_floor_rad": _number(noise.rotation_floor_rad),
        "odom_rotation_pct": _number(100 * noise.rotation_fraction),
        "odom_rotation_per_m_rad": _number(noise.rotation_per_m_rad),
        "motion_accel_psd": _number(motion.accel_psd_m2_s3),
        "motion_angular_accel_psd": _number(motion.angular_accel_psd_rad2_s3),
        "focal_sigma_pct": _number(100 * selfcal.focal_sigma_rel),
        "principal_sigma_px": _number(selfcal.principal_sigma_px),
        "distortion_sigma": _number(selfcal.distortion_sigma),
        "extrinsic_sigma_deg": _number(math.degrees(selfcal.extrinsic_rotation_sigma_rad)),
        "extrinsic_sigma_m": _number(selfcal.extrinsic_translation_sigma_m),
        "time_offset_range_ms": _number(TimeOffsetSettings().range_ms),
        "moved_min_m": _number(audit.moved_min_m),
        "moved_nsigma": _number(audit.moved_nsigma),
        "high_residual_px": _number(audit.high_residual_px),
        "max_diff_s": _number(evaluated["max_diff_s"].default),
        "rpe_delta": _number(evaluated["rpe_delta"].default),
        "rpe_unit": str(evaluated["rpe_unit"].default),
        "align": str(evaluated["align"].default),
    }
