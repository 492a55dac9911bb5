"""The tf tree of a recording: static and time-varying transforms between frames.

:class:`TfTree` looks up ``T_target_source`` through any chain of edges, static or dynamic.
Dynamic edges keep their samples as sorted arrays and are interpolated in time (linear in
translation, slerp in rotation); a stamp outside an edge's samples is an error unless it is
within ``tolerance_ns`` of the nearest one.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt

from qrgraph.errors import RecordingError, shorten
from qrgraph.geometry import (
    MAX_ABS_COORDINATE_M,
    T_from_xyz_quat_xyzw,
    interpolate_T,
    invert_T,
    matrix_to_quat_xyzw,
)
from qrgraph.io.ros import TF_MESSAGE, StampedTransform, frame_name, transforms_from_tf
from qrgraph.types import NS_PER_S, format_span, format_stamp, warning

if TYPE_CHECKING:
    from collections.abc import Iterable

    from qrgraph.io.recording import Recording
    from qrgraph.types import Finding

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

DEFAULT_TOLERANCE_NS: Final = 50_000_000
"""How far (ns) a lookup may reach beyond the first or last sample of a dynamic edge."""


@dataclass(frozen=True, slots=True)
class DynamicEdge:
    """Samples of one time-varying edge ``T_parent_child``.

    ``stamps_ns`` (N,) int64 strictly increasing; ``positions_xyz`` (N, 3) metres in the
    parent frame; ``orientations_quat_xyzw`` (N, 4).
    """

    parent_frame: str
    child_frame: str
    stamps_ns: I64
    positions_xyz: F64
    orientations_quat_xyzw: F64

    def at(self, stamp_ns: int, tolerance_ns: int, start_ns: int | None = None) -> F64:
        """``T_parent_child`` (4, 4) at ``stamp_ns``, interpolated between samples.

        An error gives times from the session start ``start_ns`` (None: outside a session).
        """
        stamps = self.stamps_ns
        first, last = int(stamps[0]), int(stamps[-1])
        if stamp_ns < first - tolerance_ns or stamp_ns > last + tolerance_ns:
            nearest = first if stamp_ns < first else last
            msg = (
                f"tf edge {self.parent_frame!r} -> {self.child_frame!r} is known over"
                f" {format_span(first, last, start_ns)}; the lookup at"
                f" {format_stamp(stamp_ns, start_ns)} is {abs(stamp_ns - nearest) / NS_PER_S:g} s"
                f" {'before' if stamp_ns < first else 'after'} it (tolerance"
                f" {tolerance_ns / NS_PER_S:g} s)"
            )
            raise RecordingError(msg)
        i = int(np.searchsorted(stamps, stamp_ns, side="right"))
        if i == 0:
            return self._sample(0)
        if i == stamps.size:
            return self._sample(stamps.size - 1)
        t0, t1 = int(stamps[i - 1]), int(stamps[i])
        alpha = (stamp_ns - t0) / (t1 - t0)
        return interpolate_T(self._sample(i - 1), self._sample(i), alpha)

    def _sample(self, i: int) -> F64:
        return T_from_xyz_quat_xyzw(self.positions_xyz[i], self.orientations_quat_xyzw[i])


def _dynamic_edge(parent: str, child: str, samples: list[StampedTransform]) -> DynamicEdge:
    stamps = np.array([s.stamp_ns for s in samples], dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    keep = np.ones(order.size, dtype=bool)
    keep[1:] = np.diff(stamps[order]) != 0
    chosen = order[keep]
    return DynamicEdge(
        parent_frame=parent,
        child_frame=child,
        stamps_ns=stamps[chosen],
        positions_xyz=np.array([samples[i].T_parent_child[:3, 3] for i in chosen]).reshape(-1, 3),
        orientations_quat_xyzw=np.array(
            [matrix_to_quat_xyzw(samples[i].T_parent_child[:3, :3]) for i in chosen]
        ).reshape(-1, 4),
    )


_Skipped = dict[tuple[str, str, str], tuple[int, list[float], int]]
"""Transforms left out, by (source, parent, child): their count, first translation and stamp."""


def _in_range(
    transforms: Iterable[StampedTransform], source: str, skipped: _Skipped
) -> list[StampedTransform]:
    """The transforms whose translation is within :data:`MAX_ABS_COORDINATE_M` on each axis.

    The others (damaged, or not metres) would put inf and NaN into every lookup through
    them; they are counted in ``skipped``.
    """
    kept = []
    for t in transforms:
        t_xyz = np.asarray(t.T_parent_child, dtype=np.float64)[:3, 3]
        if np.all(np.abs(t_xyz) <= MAX_ABS_COORDINATE_M):
            kept.append(t)
            continue
        key = (source, t.parent_frame, t.child_frame)
        count, first_xyz, first_ns = skipped.get(key, (0, t_xyz.tolist(), t.stamp_ns))
        skipped[key] = (count + 1, first_xyz, first_ns)
    return kept


def _skipped_findings(skipped: _Skipped) -> list[Finding]:
    """One ``tf_transform_out_of_range`` warning per edge and source with skipped transforms."""
    findings = []
    for (source, parent, child), (count, t_xyz, stamp_ns) in skipped.items():
        findings.append(
            warning(
                "tf_transform_out_of_range",
                f"{shorten(source)}: skipped {count} transform(s) {shorten(parent)!r} ->"
                f" {shorten(child)!r} whose translation is beyond {MAX_ABS_COORDINATE_M:g} m"
                f" (the first, at stamp {format_stamp(stamp_ns, None)}: {t_xyz}); expected metres"
                f" within {MAX_ABS_COORDINATE_M:g} m on each axis",
                child,
                source=source,
                parent=parent,
                child=child,
                skipped=count,
                translation_m=t_xyz,
                stamp_ns=stamp_ns,
            )
        )
    return findings


class TfTree:
    """Frames linked by static transforms and sampled dynamic transforms.

    Build it with :meth:`from_recording` or :meth:`from_transforms`. ``findings`` lists
    what was inconsistent, as warnings: a frame with two parents (``tf_frame_two_parents``),
    an edge both static and dynamic (``tf_edge_static_and_dynamic``), transforms skipped for
    a translation beyond :data:`~qrgraph.geometry.MAX_ABS_COORDINATE_M` on an axis
    (``tf_transform_out_of_range``, with the topic and both frames).
    """

    def __init__(
        self,
        static: dict[tuple[str, str], F64],
        dynamic: dict[tuple[str, str], DynamicEdge],
        *,
        tolerance_ns: int = DEFAULT_TOLERANCE_NS,
        findings: Iterable[Finding] = (),
    ) -> None:
        self.static = static
        self.dynamic = dynamic
        self.tolerance_ns = tolerance_ns
        self.findings: list[Finding] = list(findings)
        self._neighbours: dict[str, set[str]] = {}
        parents: dict[str, str] = {}
        for parent, child in [*static, *dynamic]:
            self._neighbours.setdefault(parent, set()).add(child)
            self._neighbours.setdefault(child, set()).add(parent)
            if parents.setdefault(child, parent) != parent:
                self.findings.append(
                    warning(
                        "tf_frame_two_parents",
                        f"tf frame {child!r} has two parents, {parents[child]!r} and {parent!r}",
                        child,
                        parents=[parents[child], parent],
                    )
                )

    @classmethod
    def from_transforms(
        cls,
        static: Iterable[StampedTransform] = (),
        dynamic: Iterable[StampedTransform] = (),
        *,
        tolerance_ns: int = DEFAULT_TOLERANCE_NS,
    ) -> TfTree:
        """A tree from static transforms (the last one per edge wins) and dynamic samples.

        Transforms with a translation beyond :data:`~qrgraph.geometry.MAX_ABS_COORDINATE_M`
        on an axis are left out and counted in a ``tf_transform_out_of_range`` finding.
        """
        skipped: _Skipped = {}
        static = _in_range(static, "static transforms", skipped)
        dynamic = _in_range(dynamic, "dynamic transforms", skipped)
        static_edges: dict[tuple[str, str], F64] = {}
        for t in static:
            static_edges[t.parent_frame, t.child_frame] = np.asarray(t.T_parent_child, float)
        samples: dict[tuple[str, str], list[StampedTransform]] = {}
        for t in dynamic:
            samples.setdefault((t.parent_frame, t.child_frame), []).append(t)
        findings = _skipped_findings(skipped)
        for key in sorted(set(static_edges) & set(samples)):
            findings.append(
                warning(
                    "tf_edge_static_and_dynamic",
                    f"tf edge {key[0]!r} -> {key[1]!r} is both static and dynamic; the dynamic"
                    " samples are used",
                    key[1],
                    parent=key[0],
                    child=key[1],
                )
            )
            del static_edges[key]
        dynamic_edges = {key: _dynamic_edge(*key, s) for key, s in samples.items()}
        return cls(static_edges, dynamic_edges, tolerance_ns=tolerance_ns, findings=findings)

    @classmethod
    def from_recording(
        cls, recording: Recording, *, tolerance_ns: int = DEFAULT_TOLERANCE_NS
    ) -> TfTree:
        """The tree of every ``tf2_msgs/TFMessage`` topic; ``*tf_static`` topics are static.

        A transform with a translation beyond :data:`~qrgraph.geometry.MAX_ABS_COORDINATE_M`
        on an axis is skipped, and counted in a finding naming its topic and frames.
        """
        topics = recording.topics_of_type(TF_MESSAGE)
        static: list[StampedTransform] = []
        dynamic: list[StampedTransform] = []
        skipped: _Skipped = {}
        if topics:
            for m in recording.messages(topics):
                is_static = m.topic.rstrip("/").endswith("tf_static")
                kept = _in_range(transforms_from_tf(m.message, m.topic), m.topic, skipped)
                (static if is_static else dynamic).extend(kept)
        tree = cls.from_transforms(static, dynamic, tolerance_ns=tolerance_ns)
        tree.findings[:0] = _skipped_findings(skipped)
        return tree

    def frames(self) -> set[str]:
        """Every frame named by an edge."""
        return set(self._neighbours)

    def has_frame(self, frame: str) -> bool:
        """Whether ``frame`` (a leading ``/`` is ignored) is in the tree."""
        return frame_name(frame) in self._neighbours

    def _component(self, frame: str) -> set[str]:
        seen = {frame}
        queue = deque([frame])
        while queue:
            for other in self._neighbours[queue.popleft()]:
                if other not in seen:
                    seen.add(other)
                    queue.append(other)
        return seen

    def _check(self, frame: str) -> None:
        if frame not in self._neighbours:
            msg = f"frame {frame!r} is not in tf; frames present: {sorted(self._neighbours)}"
            raise RecordingError(msg)

    def path(self, target_frame: str, source_frame: str) -> list[str]:
        """Frames from ``target_frame`` to ``source_frame`` along tf edges, both included."""
        target, source = frame_name(target_frame), frame_name(source_frame)
        if target == source:
            return [target]
        self._check(target)
        self._check(source)
        previous: dict[str, str] = {target: target}
        queue = deque([target])
        while queue and source not in previous:
            frame = queue.popleft()
            for other in sorted(self._neighbours[frame]):
                if other not in previous:
                    previous[other] = frame
                    queue.append(other)
        if source not in previous:
            msg = (
                f"frames {target!r} and {source!r} are not connected in tf; {target!r} connects"
                f" to {sorted(self._component(target))}, {source!r} to"
                f" {sorted(self._component(source))}"
            )
            raise RecordingError(msg)
        chain = [source]
        while chain[-1] != target:
            chain.append(previous[chain[-1]])
        return chain[::-1]

    def connected(self, frame_a: str, frame_b: str) -> bool:
        """Whether a chain of edges links the two frames (a frame is linked to itself)."""
        a, b = frame_name(frame_a), frame_name(frame_b)
        if a == b:
            return True
        if a not in self._neighbours or b not in self._neighbours:
            return False
        return b in self._component(a)

    def is_static(self, target_frame: str, source_frame: str) -> bool:
        """Whether the chain between the two frames has only static edges."""
        chain = self.path(target_frame, source_frame)
        return all(
            (a, b) in self.static or (b, a) in self.static for a, b in itertools.pairwise(chain)
        )

    def _edge(self, a: str, b: str, stamp_ns: int | None, start_ns: int | None) -> F64:
        """``T_a_b`` for two adjacent frames."""
        for parent, child, invert in ((a, b, False), (b, a, True)):
            T = self.static.get((parent, child))
            if T is None and (parent, child) in self.dynamic:
                edge = self.dynamic[parent, child]
                if stamp_ns is None:
                    msg = f"tf edge {parent!r} -> {child!r} is dynamic; the lookup needs a stamp"
                    raise RecordingError(msg)
                T = edge.at(stamp_ns, self.tolerance_ns, start_ns)
            if T is not None:
                return invert_T(T) if invert else T
        msg = f"no tf edge between {a!r} and {b!r}"
        raise RecordingError(msg)

    def lookup(
        self,
        target_frame: str,
        source_frame: str,
        stamp_ns: int | None = None,
        *,
        start_ns: int | None = None,
    ) -> F64:
        """``T_target_source`` (4, 4), so that ``p_target = T @ p_source``.

        ``stamp_ns`` is needed when the chain crosses a dynamic edge. ``start_ns`` is the
        session start an error gives times from (None: outside a session, absolute stamps).
        """
        chain = self.path(target_frame, source_frame)
        T = np.eye(4)
        for a, b in itertools.pairwise(chain):
            T = T @ self._edge(a, b, stamp_ns, start_ns)
        return T
