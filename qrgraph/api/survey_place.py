"""Sessions solved in a local frame, placed in map through the labels they share.

A session that knew no landmark position is refined in a local frame, anchored on one of its
labels; :func:`place_sessions` puts it in map through the labels it shares with sessions
already there, before the site solve estimates its frame.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from qrgraph.api.executors import SurveyError

if TYPE_CHECKING:
    from collections.abc import Sequence

    from qrgraph.api.survey import SessionOutcome
    from qrgraph.graph.fuse import SessionGaussian


def place_sessions(outcomes: Sequence[SessionOutcome]) -> list[SessionOutcome]:
    """Each session of a local frame placed in map through the labels it shares.

    Sessions in map place the labels they saw; a session in a local frame that shares labels
    (family and id) with placed sessions is put at the frame that best lays its estimates of
    them onto theirs (:func:`~qrgraph.graph.fuse.frame_from_shared`; the nearest session in
    the given order for each label), and then places its own labels; and so on. A session
    left with no shared label is refused, named, with why.
    """
    from qrgraph.graph.fuse import frame_from_shared  # noqa: PLC0415

    out = list(outcomes)
    placed = {s for s, o in enumerate(out) if o.gaussian.anchor is None}
    if not placed:
        names = ", ".join(f"{o.name!r} (anchored on {o.gaussian.anchor!r})" for o in out)
        msg = (
            f"no session knows a landmark position: every one is in a local frame ({names});"
            " give --map with the positions of some of their labels, or add a session whose"
            " codes state their positions"
        )
        raise SurveyError(msg)
    while len(placed) < len(out):
        progress = False
        for s, outcome in enumerate(out):
            if s in placed:
                continue
            g = outcome.gaussian
            local, in_map, through = [], [], []
            for j, key in enumerate(zip(g.families, g.landmark_ids, strict=True)):
                holders = sorted(
                    (abs(r - s), r, i)
                    for r in placed
                    for i in [_landmark_index(out[r].gaussian, key)]
                    if i is not None
                )
                if holders:
                    _, r, i = holders[0]
                    local.append(g.T_local_landmark[j])
                    in_map.append(out[r].gaussian.T_map_landmark[i])
                    through.append(key[1])
            if not local:
                continue
            T_map_local, used = frame_from_shared(local, in_map)
            out[s] = outcome.placed(T_map_local, [through[i] for i in used])
            placed.add(s)
            progress = True
        if not progress:
            break
    left = [o for s, o in enumerate(out) if s not in placed]
    if left:
        said = "; ".join(
            f"session {o.name!r} (anchored on {o.gaussian.anchor!r}) saw"
            f" {sorted(o.gaussian.landmark_ids)}, none of which a session in map saw"
            for o in left
        )
        msg = (
            f"cannot place {len(left)} session(s) in map: each knows no landmark position and"
            f" shares no label with a session that does: {said}; give --map with the positions"
            " of some of their labels, or add a session that sees them and known ones"
        )
        raise SurveyError(msg)
    return out


def _landmark_index(gaussian: SessionGaussian, key: tuple[str, str]) -> int | None:
    """The index of the label ``(family, id)`` in a session's Gaussian, None if not seen."""
    for j, seen in enumerate(zip(gaussian.families, gaussian.landmark_ids, strict=True)):
        if seen == key:
            return j
    return None
