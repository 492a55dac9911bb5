"""The counts of a detection run: :class:`DetectTally` while it runs, :class:`DetectReport` after.

A tally counts frames, skipped frames with their reasons, codes, rejections and payload
conflicts (one id carried by different payloads, :class:`PayloadConflict`). It can be saved
and restored as JSON data (:meth:`DetectTally.state`), so that an interrupted run resumes
with its counts. The report is the frozen counts, written as the summary of
``detections.jsonl`` (:meth:`DetectReport.to_json`).
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final, NamedTuple

from qrgraph import __version__
from qrgraph.detection.records import payload_bytes, payload_text
from qrgraph.types import Finding

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    from qrgraph.detection.frame import FrameResult
    from qrgraph.types import Detection


class PayloadConflict(NamedTuple):
    """One landmark id carried by two different payloads, with where each was first seen."""

    landmark_id: str
    first_payload: bytes
    first_stamp_ns: int
    first_camera: str
    second_payload: bytes
    second_stamp_ns: int
    second_camera: str


@dataclass(frozen=True, slots=True, kw_only=True)
class DetectReport:
    """Counts of a detection run over a recording or a set of images.

    ``frames_skipped`` maps a reason (the error with its numbers replaced by ``N``) to a
    count, ``skipped_examples`` keeps the first few full messages. ``recorded_detections``
    counts detections taken from recorded AprilTag topics. ``cached`` says the detections
    were read from the cache (:func:`qrgraph.detection.cache.detect_cached`); the counts are
    then those of the run that filled it, and ``elapsed_s`` is this run's.
    """

    recording: str
    decoder: str
    frames: int
    frames_skipped: Mapping[str, int]
    skipped_examples: tuple[str, ...]
    codes_found: int
    detections: int
    recorded_detections: int
    unrefined: int
    payload_rejections: Mapping[str, int]
    quad_rejections: Mapping[str, int]
    conflicts: tuple[PayloadConflict, ...]
    detections_by_camera: Mapping[str, int]
    landmark_ids: tuple[str, ...]
    elapsed_s: float
    findings: tuple[Finding, ...] = ()
    tags: tuple[str, ...] = ()
    cached: bool = False

    def to_json(self) -> dict[str, Any]:
        """The report as JSON-ready data; payloads as text in a named encoding."""
        return {
            "recording": self.recording,
            "decoder": self.decoder,
            "tags": list(self.tags),
            "qrgraph_version": __version__,
            "cached": self.cached,
            "frames": self.frames,
            "frames_skipped": dict(self.frames_skipped),
            "skipped_examples": list(self.skipped_examples),
            "codes_found": self.codes_found,
            "detections": self.detections,
            "recorded_detections": self.recorded_detections,
            "unrefined": self.unrefined,
            "payload_rejections": dict(self.payload_rejections),
            "quad_rejections": dict(self.quad_rejections),
            "conflicts": [
                {
                    "landmark_id": c.landmark_id,
                    "first": _seen(c.first_payload, c.first_stamp_ns, c.first_camera),
                    "second": _seen(c.second_payload, c.second_stamp_ns, c.second_camera),
                }
                for c in self.conflicts
            ],
            "detections_by_camera": dict(self.detections_by_camera),
            "landmark_ids": list(self.landmark_ids),
            "elapsed_s": round(self.elapsed_s, 3),
            "findings": [f.to_json() for f in self.findings],
        }

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> DetectReport:
        """The report back from :meth:`to_json` (raises KeyError / TypeError if malformed)."""

        def payload(seen: Mapping[str, Any]) -> bytes:
            return payload_bytes(seen["payload"], seen["payload_encoding"], "report")

        return cls(
            recording=str(obj["recording"]),
            decoder=str(obj["decoder"]),
            tags=tuple(obj["tags"]),
            cached=bool(obj["cached"]),
            frames=int(obj["frames"]),
            frames_skipped=dict(obj["frames_skipped"]),
            skipped_examples=tuple(obj["skipped_examples"]),
            codes_found=int(obj["codes_found"]),
            detections=int(obj["detections"]),
            recorded_detections=int(obj["recorded_detections"]),
            unrefined=int(obj["unrefined"]),
            payload_rejections=dict(obj["payload_rejections"]),
            quad_rejections=dict(obj["quad_rejections"]),
            conflicts=tuple(
                PayloadConflict(
                    landmark_id=c["landmark_id"],
                    first_payload=payload(c["first"]),
                    first_stamp_ns=int(c["first"]["stamp_ns"]),
                    first_camera=c["first"]["camera"],
                    second_payload=payload(c["second"]),
                    second_stamp_ns=int(c["second"]["stamp_ns"]),
                    second_camera=c["second"]["camera"],
                )
                for c in obj["conflicts"]
            ),
            detections_by_camera=dict(obj["detections_by_camera"]),
            landmark_ids=tuple(obj["landmark_ids"]),
            elapsed_s=float(obj["elapsed_s"]),
            findings=tuple(Finding.from_json(f) for f in obj["findings"]),
        )

    def summary(self) -> str:
        """A few lines for the terminal."""
        skipped = sum(self.frames_skipped.values())
        lines = [
            (
                f"frames: {self.frames} ({skipped} skipped), codes decoded: {self.codes_found},"
                f" detections: {self.detections} ({self.recorded_detections} recorded,"
                f" {self.unrefined} unrefined), landmarks: {len(self.landmark_ids)}"
                + (" (from the cache)" if self.cached else "")
            ),
        ]
        for title, counts in (
            ("skipped frames", self.frames_skipped),
            ("payload rejections", self.payload_rejections),
            ("quad rejections", self.quad_rejections),
        ):
            if counts:
                text = ", ".join(f"{reason}: {n}" for reason, n in sorted(counts.items()))
                lines.append(f"{title}: {text}")
        lines.extend(
            f"payload conflict for id {c.landmark_id!r}: {_text(c.first_payload)!r} vs"
            f" {_text(c.second_payload)!r}"
            for c in self.conflicts
        )
        lines.extend(f"warning: {f.message}" for f in self.findings if f.severity != "info")
        return "\n".join(lines)


def _seen(payload: bytes, stamp_ns: int, camera: str) -> dict[str, Any]:
    text, encoding = payload_text(payload)
    return {"payload": text, "payload_encoding": encoding, "stamp_ns": stamp_ns, "camera": camera}


def _text(payload: bytes) -> str:
    return payload.decode("utf-8", errors="backslashreplace")


_MAX_EXAMPLES: Final = 20


@dataclass(slots=True)
class DetectTally:
    """Running counts of a detection run; :meth:`report` freezes them."""

    frames: int = 0
    frames_skipped: Counter[str] = field(default_factory=Counter)
    skipped_examples: list[str] = field(default_factory=list)
    codes_found: int = 0
    detections: int = 0
    recorded_detections: int = 0
    unrefined: int = 0
    payload_rejections: Counter[str] = field(default_factory=Counter)
    quad_rejections: Counter[str] = field(default_factory=Counter)
    by_camera: Counter[str] = field(default_factory=Counter)
    payloads: dict[str, tuple[bytes, int, str]] = field(default_factory=dict)
    conflicts: dict[tuple[str, bytes], PayloadConflict] = field(default_factory=dict)
    findings: list[Finding] = field(default_factory=list)

    def skip(self, err: Exception) -> None:
        """Count a frame that could not be used."""
        text = str(err)
        reason = re.sub(r"\d+", "N", text.partition(": ")[2] or text)
        self.frames_skipped[reason] += 1
        if len(self.skipped_examples) < _MAX_EXAMPLES:
            self.skipped_examples.append(text)

    def add_frame(self, result: FrameResult) -> None:
        """Count one detected frame."""
        self.frames += 1
        self.codes_found += result.codes_found
        self.unrefined += result.unrefined
        for rejection in result.rejections:
            is_payload = rejection.kind == "payload"
            target = self.payload_rejections if is_payload else self.quad_rejections
            target[rejection.reason] += 1
        for det in result.detections:
            self.add_detection(det)

    def add_detection(self, det: Detection, *, recorded: bool = False) -> None:
        """Count one detection and check its payload against the id's first payload."""
        self.detections += 1
        self.recorded_detections += recorded
        self.by_camera[det.camera] += 1
        key = f"{det.family}:{det.landmark_id}"
        payload = det.payload if det.payload is not None else b""
        first = self.payloads.setdefault(key, (payload, det.stamp_ns, det.camera))
        if first[0] != payload and (key, payload) not in self.conflicts:
            self.conflicts[(key, payload)] = PayloadConflict(
                landmark_id=det.landmark_id,
                first_payload=first[0],
                first_stamp_ns=first[1],
                first_camera=first[2],
                second_payload=payload,
                second_stamp_ns=det.stamp_ns,
                second_camera=det.camera,
            )

    def state(self) -> dict[str, Any]:
        """The counts as JSON data, for a checkpoint (:meth:`from_state` restores them)."""
        state = self.report("", "", 0.0).to_json()
        state["first_payloads"] = {k: _seen(*first) for k, first in self.payloads.items()}
        state["conflict_keys"] = [k for k, _ in self.conflicts]
        return state

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> DetectTally:
        """The counts of :meth:`state` (raises KeyError / TypeError / ValueError if malformed)."""
        report = DetectReport.from_json(state)
        firsts = {
            key: (
                payload_bytes(seen["payload"], seen["payload_encoding"], "checkpoint"),
                int(seen["stamp_ns"]),
                str(seen["camera"]),
            )
            for key, seen in state["first_payloads"].items()
        }
        keys = [str(k) for k in state["conflict_keys"]]
        return cls(
            frames=report.frames,
            frames_skipped=Counter(report.frames_skipped),
            skipped_examples=list(report.skipped_examples),
            codes_found=report.codes_found,
            detections=report.detections,
            recorded_detections=report.recorded_detections,
            unrefined=report.unrefined,
            payload_rejections=Counter(report.payload_rejections),
            quad_rejections=Counter(report.quad_rejections),
            by_camera=Counter(report.detections_by_camera),
            payloads=firsts,
            conflicts={
                (k, c.second_payload): c for k, c in zip(keys, report.conflicts, strict=True)
            },
            findings=list(report.findings),
        )

    def report(
        self, recording: str, decoder: str, elapsed_s: float, *, tags: Sequence[str] = ()
    ) -> DetectReport:
        """The frozen counts."""
        ids = sorted({key.partition(":")[2] for key in self.payloads})
        return DetectReport(
            recording=recording,
            decoder=decoder,
            tags=tuple(tags),
            frames=self.frames,
            frames_skipped=dict(self.frames_skipped),
            skipped_examples=tuple(self.skipped_examples),
            codes_found=self.codes_found,
            detections=self.detections,
            recorded_detections=self.recorded_detections,
            unrefined=self.unrefined,
            payload_rejections=dict(self.payload_rejections),
            quad_rejections=dict(self.quad_rejections),
            conflicts=tuple(self.conflicts.values()),
            detections_by_camera=dict(self.by_camera),
            landmark_ids=tuple(ids),
            elapsed_s=elapsed_s,
            findings=tuple(self.findings),
        )
