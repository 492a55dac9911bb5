"""``qrgraph survey``: one site map from several sessions (a thin layer over the API)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from qrgraph.commands.common import print_findings, say

if TYPE_CHECKING:
    import argparse


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph survey`` with the parsed ``args``."""
    from qrgraph.api.survey import (  # noqa: PLC0415
        LocalExecutor,
        RayExecutor,
        SurveyOptions,
        import_ray,
        survey,
    )

    if args.ray is not None:
        import_ray()  # says how to install it before any work
        executor: LocalExecutor | RayExecutor = RayExecutor(args.ray or None)
    else:
        executor = LocalExecutor(args.workers)
    options = SurveyOptions(mode=args.mode)
    result = survey(args.recordings, map=args.map, options=options, executor=executor)
    written = result.write(args.out, force=args.force)
    print_findings(args, result.findings)
    moved = sum(f.kind == "moved_between_sessions" for f in result.findings)
    say(
        args,
        f"{len(result.sessions)} sessions, {len(result.site_map())} landmarks"
        f" ({moved} moved between sessions) -> {written[-1].parent}",
    )
    return 0
