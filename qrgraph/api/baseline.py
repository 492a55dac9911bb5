"""``qrgraph baseline``: the founding paper's per-frame method over a recording, in memory.

Li, Yu and Sheng (2023): PnP per code, the payload's partition, depth-weighted fusion. It
runs on the same detections as refine, so that the two differ only in estimation.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from qrgraph.api.session import SessionInputs, open_session
from qrgraph.errors import RecordingError

if TYPE_CHECKING:
    from qrgraph.baseline.paper import BaselineStats, PnpMethod
    from qrgraph.detection.decoders import DecoderName
    from qrgraph.types import Finding, LandmarkMap, Trajectory

BASELINE_OUTPUTS: Final = ("trajectory.tum", "baseline_summary.json")


@dataclass(frozen=True, slots=True, kw_only=True)
class BaselineResult:
    """What the baseline placed: its trajectory, counts, skipped codes by reason, findings."""

    recording: str
    trajectory: Trajectory
    stats: BaselineStats
    elapsed_s: float
    findings: tuple[Finding, ...]
    rejected_payloads: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        """``baseline_summary.json``."""
        return {
            "recording": self.recording,
            "method": "Li, Yu and Sheng (2023), per frame",
            "frames_with_codes": self.stats.frames,
            "frames_solved": self.stats.frames_solved,
            "codes_used": self.stats.codes_used,
            "codes_skipped": dict(sorted(self.stats.skipped.items())),
            "estimated_sizes_m": {
                k: sorted(v)[len(v) // 2] for k, v in sorted(self.stats.estimated_sizes_m.items())
            },
            "poses": len(self.trajectory),
            "elapsed_s": self.elapsed_s,
            "ms_per_frame": 1000 * self.elapsed_s / max(self.stats.frames, 1),
            "findings": [f.to_json() for f in self.findings],
            "rejected_payloads": list(self.rejected_payloads),
        }

    def write(self, out_dir: Path | str, *, force: bool = False) -> tuple[Path, ...]:
        """Write ``trajectory.tum`` and ``baseline_summary.json``; the summary last."""
        from qrgraph.api.outputs import check_outputs  # noqa: PLC0415
        from qrgraph.io.atomic import atomic_write_text  # noqa: PLC0415
        from qrgraph.io.tum import write_tum  # noqa: PLC0415

        out_dir = Path(out_dir)
        check_outputs(out_dir, BASELINE_OUTPUTS, force=force)
        written = tuple(out_dir / name for name in BASELINE_OUTPUTS)
        write_tum(written[0], self.trajectory)
        atomic_write_text(written[1], json.dumps(self.to_json(), indent=2) + "\n")
        return written


def baseline(
    recording: Path | str | SessionInputs,
    *,
    map: Path | str | LandmarkMap | None = None,  # noqa: A002 - the library's word for it
    pnp: PnpMethod = "ippe",
    decoder: DecoderName = "auto",
) -> BaselineResult:
    """The founding paper's method over a recording; nothing is written."""
    from qrgraph.baseline.paper import BaselineCamera, run_baseline  # noqa: PLC0415
    from qrgraph.detection.payload import payload_facts  # noqa: PLC0415
    from qrgraph.detection.report import DetectTally  # noqa: PLC0415
    from qrgraph.detection.stream import detect_recording  # noqa: PLC0415
    from qrgraph.io.mapfile import load_run_map  # noqa: PLC0415
    from qrgraph.io.session import require_calibrations, require_camera_frames  # noqa: PLC0415

    if isinstance(recording, SessionInputs):
        inputs = recording
    else:
        inputs = SessionInputs(recording_path=Path(recording))
    landmark_map = load_run_map(Path(map) if isinstance(map, str) else map)
    started = time.perf_counter()
    opened, layout, tf = open_session(inputs)
    require_calibrations(layout)
    require_camera_frames(layout, tf)
    cameras = {
        camera.name: BaselineCamera(
            calibration=camera.calibration,
            T_base_cam=tf.lookup(layout.base_frame, camera.frame_id),
        )
        for camera in layout.cameras
        if camera.calibration is not None
    }
    tally = DetectTally(findings=[*opened.findings, *layout.findings])
    detections = list(detect_recording(opened, layout, decoder=decoder, tally=tally))
    facts, refused = payload_facts(detections)
    result = run_baseline(detections, cameras, facts, landmark_map=landmark_map, pnp=pnp)
    if len(result.trajectory) == 0:
        msg = (
            f"the baseline placed no frame of {opened.path}: {len(detections)} detections,"
            f" codes skipped {result.stats.skipped}; it needs codes whose payload or --map"
            " gives position and heading"
        )
        raise RecordingError(msg)
    return BaselineResult(
        recording=str(opened.path),
        trajectory=result.trajectory,
        stats=result.stats,
        elapsed_s=time.perf_counter() - started,
        findings=tuple(tally.findings),
        rejected_payloads=tuple(refused),
    )
