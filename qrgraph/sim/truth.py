"""Read back a simulated session's ground truth (``DIR/truth/``, see ``docs/formats.md``).

The truth is what later stages are measured against: the true trajectory and landmarks, the
rig, the printed payloads, and the true corners of every code view, which
:meth:`SimTruth.detections` turns into :class:`~qrgraph.types.Detection` records (optionally
with pixel noise) for tests of the stages after detection.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from qrgraph.errors import SimulationError
from qrgraph.geometry import T_from_xyz_quat_xyzw
from qrgraph.io.mapfile import load_map
from qrgraph.io.tum import read_tum
from qrgraph.types import CameraCalibration, Detection, LandmarkMap, Trajectory

if TYPE_CHECKING:
    from pathlib import Path

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True, kw_only=True)
class TruthCamera:
    """One simulated camera: its calibration, ``T_base_cam`` (4, 4) and topics."""

    name: str
    calibration: CameraCalibration
    T_base_cam: F64
    image_topic: str
    info_topic: str


@dataclass(frozen=True, slots=True, kw_only=True)
class CornerRow:
    """The four true corners (4, 2) px, TL, TR, BR, BL, of one code in one frame."""

    stamp_ns: int
    camera: str
    landmark_id: str
    corners_px: F64
    px_per_module: float
    view_angle_deg: float
    in_image: bool


@dataclass(frozen=True, slots=True, kw_only=True)
class SimTruth:
    """Everything in a simulated session's ``truth/`` folder."""

    trajectory: Trajectory
    landmarks: LandmarkMap
    cameras: tuple[TruthCamera, ...]
    payloads: dict[str, str]
    corners: tuple[CornerRow, ...]

    def position_errors_m(self, estimate: Trajectory) -> F64:
        """Position errors (N,) of ``estimate`` against the true trajectory at its stamps.

        The truth is interpolated at each estimated stamp; stamps outside its span are left
        out.
        """
        T = self.trajectory.poses_at(estimate.stamps_ns)
        ok = np.isfinite(T[:, 0, 0])
        return np.asarray(
            np.linalg.norm(T[ok, :3, 3] - estimate.positions_xyz[ok], axis=1), dtype=np.float64
        )

    def detections(
        self,
        *,
        sigma_px: float = 0.0,
        seed: int = 0,
        min_px_per_module: float = 0.0,
    ) -> list[Detection]:
        """The true corners of every fully visible code view as detections.

        Gaussian noise of ``sigma_px`` is added to each coordinate; views below
        ``min_px_per_module`` are left out (a real detector would not read them).
        """
        rng = np.random.default_rng(seed)
        out = []
        for row in self.corners:
            if not row.in_image or row.px_per_module < min_px_per_module:
                continue
            noise = rng.normal(0.0, sigma_px, (4, 2)) if sigma_px > 0 else 0.0
            out.append(
                Detection(
                    stamp_ns=row.stamp_ns,
                    camera=row.camera,
                    family="qr",
                    landmark_id=row.landmark_id,
                    corners_px=row.corners_px + noise,
                    payload=self.payloads[row.landmark_id].encode(),
                    sigma_px=max(sigma_px, 0.1),
                    source="truth",
                )
            )
        return out


def _camera(entry: dict[str, Any], path: Path) -> TruthCamera:
    try:
        pose = entry["T_base_cam"]
        calibration = CameraCalibration(
            frame_id=str(entry["frame_id"]),
            width_px=int(entry["width_px"]),
            height_px=int(entry["height_px"]),
            K=np.asarray(entry["K"], dtype=np.float64),
            distortion_model=str(entry["distortion_model"]),
            D=np.asarray(entry["D"], dtype=np.float64),
        )
        return TruthCamera(
            name=str(entry["name"]),
            calibration=calibration,
            T_base_cam=T_from_xyz_quat_xyzw(pose["position_m"], pose["orientation_xyzw"]),
            image_topic=str(entry["image_topic"]),
            info_topic=str(entry["info_topic"]),
        )
    except (KeyError, TypeError, ValueError) as err:
        msg = f"{path}: camera entry is not the simulator's format ({err!r})"
        raise SimulationError(msg) from err


def _corner_rows(path: Path) -> tuple[CornerRow, ...]:
    corners: dict[tuple[int, str, str], F64] = {}
    in_image: dict[tuple[int, str, str], bool] = {}
    quality: dict[tuple[int, str, str], tuple[float, float]] = {}
    with path.open(newline="", encoding="utf-8") as stream:
        for row in csv.DictReader(stream):
            key = (int(row["stamp_ns"]), row["camera"], row["landmark_id"])
            px = corners.setdefault(key, np.zeros((4, 2)))
            px[int(row["corner"])] = (float(row["u_px"]), float(row["v_px"]))
            in_image[key] = in_image.get(key, True) and row["in_image"] == "1"
            quality[key] = (float(row["px_per_module"]), float(row["view_angle_deg"]))
    return tuple(
        CornerRow(
            stamp_ns=key[0],
            camera=key[1],
            landmark_id=key[2],
            corners_px=px,
            px_per_module=quality[key][0],
            view_angle_deg=quality[key][1],
            in_image=in_image[key],
        )
        for key, px in sorted(corners.items())
    )


def load_truth(session_dir: Path) -> SimTruth:
    """Ground truth of a session written by :func:`qrgraph.sim.session.simulate`."""
    truth_dir = session_dir / "truth"
    if not truth_dir.is_dir():
        msg = f"{session_dir} has no truth/ folder; is it a simulated session?"
        raise SimulationError(msg)
    rig = json.loads((truth_dir / "rig.json").read_text(encoding="utf-8"))
    payloads = json.loads((truth_dir / "payloads.json").read_text(encoding="utf-8"))
    return SimTruth(
        trajectory=read_tum(truth_dir / "trajectory.tum"),
        landmarks=load_map(truth_dir / "landmarks.json"),
        cameras=tuple(_camera(entry, truth_dir / "rig.json") for entry in rig["cameras"]),
        payloads={key: value["payload"] for key, value in payloads.items()},
        corners=_corner_rows(truth_dir / "corners.csv"),
    )
