"""``qrgraph survey``: one site map from several sessions (a thin layer over the API)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from qrgraph.commands.common import guarded_out, print_findings, run_inputs, say

if TYPE_CHECKING:
    import argparse


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph survey`` with the parsed ``args``.

    The output folder is guarded (:func:`~qrgraph.commands.common.guarded_out`).
    """
    from qrgraph.api.survey import SURVEY_OUTPUTS  # noqa: PLC0415

    with guarded_out(args, args.out, SURVEY_OUTPUTS, run_inputs(args, args.recordings)):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from qrgraph.api.outputs import check_outputs  # noqa: PLC0415
    from qrgraph.api.survey import (  # noqa: PLC0415
        SURVEY_OUTPUTS,
        LocalExecutor,
        RayExecutor,
        SurveyOptions,
        import_ray,
        survey,
    )
    from qrgraph.detection.cache import CACHE_DIR_NAME  # noqa: PLC0415

    if args.ray is not None:
        import_ray()  # says how to install it before any work
        executor: LocalExecutor | RayExecutor = RayExecutor(args.ray or None)
    else:
        executor = LocalExecutor(args.workers)
    check_outputs(args.out, SURVEY_OUTPUTS, force=args.force)  # before any work
    options = SurveyOptions(mode=args.mode)
    result = survey(
        args.recordings,
        map=args.map,
        options=options,
        executor=executor,
        cache_dir=args.out / CACHE_DIR_NAME,
        command_line=getattr(args, "command_line", None),
    )
    written = result.write(args.out, force=args.force, report=not args.no_report)
    print_findings(args, result.findings)
    moved = sum(f.kind == "moved_between_sessions" for f in result.findings)
    since = ""
    if result.since_map is not None:
        counts = [
            sum(label.status == status for label in result.since_map.labels)
            for status in ("moved_since_map", "missing", "new")
        ]
        since = "; since the map: {} moved, {} missing, {} new".format(*counts)
    say(
        args,
        f"{len(result.sessions)} sessions, {len(result.site_map())} landmarks"
        f" ({moved} moved between sessions{since}) -> {written[-1].parent}",
    )
    return 0
