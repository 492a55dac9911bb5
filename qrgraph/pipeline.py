"""Chains of stages behind the commands: recording -> detections -> estimate -> files.

Each chain opens the recording read-only, finds what it needs by message type (with the
CLI's overrides), runs the stages, and writes its outputs atomically, refusing to overwrite
them without ``force``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from qrgraph.errors import OutputError, PayloadError, RecordingError
from qrgraph.io.atomic import make_output_dir

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping, Sequence
    from pathlib import Path

    from qrgraph.baseline.paper import BaselineStats, PnpMethod
    from qrgraph.detection.decoders import DecoderName
    from qrgraph.io.recording import Recording
    from qrgraph.io.session import SessionLayout
    from qrgraph.io.tf import TfTree
    from qrgraph.types import CameraCalibration, Detection, PayloadFacts


@dataclass(frozen=True, slots=True, kw_only=True)
class SessionInputs:
    """Where a command reads from: the recording and the CLI's overrides."""

    recording_path: Path
    image_topics: Sequence[str] | None = None
    info_topics: Sequence[str] | None = None
    detection_topics: Sequence[str] | None = None
    odom_topic: str | None = None
    online_topics: Sequence[str] | None = None
    base_frame: str = "base_link"
    calibrations: Mapping[str, CameraCalibration] | None = None


def open_session(inputs: SessionInputs) -> tuple[Recording, SessionLayout, TfTree]:
    """Open a recording, read its tf, and find what qrgraph will use in it."""
    from qrgraph.io.recording import open_recording  # noqa: PLC0415
    from qrgraph.io.session import (  # noqa: PLC0415
        discover,
        require_image_sizes,
        require_observations,
    )
    from qrgraph.io.tf import TfTree  # noqa: PLC0415

    recording = open_recording(inputs.recording_path)
    tf = TfTree.from_recording(recording)
    layout = discover(
        recording,
        image_topics=inputs.image_topics,
        info_topics=inputs.info_topics,
        detection_topics=inputs.detection_topics,
        odom_topic=inputs.odom_topic,
        online_topics=inputs.online_topics,
        base_frame=inputs.base_frame,
        tf=tf,
        calibrations=inputs.calibrations,
    )
    require_observations(layout, recording)
    require_image_sizes(recording, layout)
    return recording, layout, tf


def check_outputs(out_dir: Path, names: Sequence[str], *, force: bool) -> None:
    """Refuse to overwrite existing outputs unless ``force``; create ``out_dir``."""
    existing = [name for name in names if (out_dir / name).exists()]
    if existing and not force:
        msg = f"{out_dir} already holds {existing}; pass --force to overwrite them"
        raise OutputError(msg)
    make_output_dir(out_dir)


def payload_facts(detections: Iterable[Detection]) -> tuple[dict[str, PayloadFacts], list[str]]:
    """Facts of each landmark's first parsable payload, and the refused payloads with reasons."""
    from qrgraph.detection.payload import parse_payload  # noqa: PLC0415

    facts: dict[str, PayloadFacts] = {}
    refused: list[str] = []
    tried: set[bytes] = set()
    for det in detections:
        if det.payload is None or det.payload in tried:
            continue
        tried.add(det.payload)
        try:
            parsed = parse_payload(det.payload)
        except PayloadError as err:
            refused.append(f"payload of {det.landmark_id!r}: {err}")
            continue
        facts.setdefault(det.landmark_id, parsed)
    return facts, refused


@dataclass(frozen=True, slots=True, kw_only=True)
class BaselineReport:
    """What ``qrgraph baseline`` did: counts, skipped codes by reason, and its outputs."""

    recording: str
    stats: BaselineStats
    poses: int
    elapsed_s: float
    outputs: tuple[str, ...]
    warnings: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        """The report as plain JSON types."""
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
            "poses": self.poses,
            "elapsed_s": self.elapsed_s,
            "ms_per_frame": 1000 * self.elapsed_s / max(self.stats.frames, 1),
            "warnings": list(self.warnings),
        }


BASELINE_OUTPUTS = ("trajectory.tum", "baseline_summary.json")


def run_baseline_recording(
    inputs: SessionInputs,
    out_dir: Path,
    *,
    map_path: Path | None = None,
    pnp: PnpMethod = "ippe",
    decoder: DecoderName = "auto",
    force: bool = False,
) -> BaselineReport:
    """The founding paper's method over a recording; writes ``trajectory.tum`` and a summary."""
    from qrgraph.baseline.paper import BaselineCamera, run_baseline  # noqa: PLC0415
    from qrgraph.detection.detector import DetectTally, detect_recording  # noqa: PLC0415
    from qrgraph.io.atomic import atomic_write_text  # noqa: PLC0415
    from qrgraph.io.mapfile import load_run_map  # noqa: PLC0415
    from qrgraph.io.session import require_calibrations, require_camera_frames  # noqa: PLC0415
    from qrgraph.io.tum import write_tum  # noqa: PLC0415

    landmark_map = load_run_map(map_path)
    check_outputs(out_dir, BASELINE_OUTPUTS, force=force)
    started = time.perf_counter()
    recording, layout, tf = open_session(inputs)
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
    tally = DetectTally(warnings=[*recording.warnings, *layout.warnings])
    detections = list(detect_recording(recording, layout, decoder=decoder, tally=tally))
    facts, refused = payload_facts(detections)
    result = run_baseline(detections, cameras, facts, landmark_map=landmark_map, pnp=pnp)
    if len(result.trajectory) == 0:
        msg = (
            f"the baseline placed no frame of {recording.path}: {len(detections)} detections,"
            f" codes skipped {result.stats.skipped}; it needs codes whose payload or --map"
            " gives position and heading"
        )
        raise RecordingError(msg)
    write_tum(out_dir / "trajectory.tum", result.trajectory)
    report = BaselineReport(
        recording=str(recording.path),
        stats=result.stats,
        poses=len(result.trajectory),
        elapsed_s=time.perf_counter() - started,
        outputs=tuple(str(out_dir / name) for name in BASELINE_OUTPUTS),
        warnings=(*tally.warnings, *refused),
    )
    summary = json.dumps(report.to_json(), indent=2) + "\n"
    atomic_write_text(out_dir / "baseline_summary.json", summary)
    return report
