"""``qrgraph audit``: refine, audit the deployment, and write both sets of files."""

from __future__ import annotations

from typing import TYPE_CHECKING

from qrgraph.commands.common import (
    given,
    guarded_out,
    output_options,
    print_findings,
    refine_options,
    run_inputs,
    say,
    session_inputs,
)
from qrgraph.errors import QrgraphError

if TYPE_CHECKING:
    import argparse


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph audit`` with the parsed ``args``.

    The output folder is guarded (:func:`~qrgraph.commands.common.guarded_out`).
    """
    from qrgraph.api.audit import AUDIT_OUTPUTS  # noqa: PLC0415
    from qrgraph.api.outputs import REFINE_OUTPUTS  # noqa: PLC0415

    names = (*AUDIT_OUTPUTS, *REFINE_OUTPUTS)
    with guarded_out(args, args.out, names, run_inputs(args, [args.recording])):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from qrgraph.api.audit import AUDIT_OUTPUTS, AuditOptions, audit  # noqa: PLC0415
    from qrgraph.api.outputs import REFINE_OUTPUTS, check_outputs  # noqa: PLC0415
    from qrgraph.commands.refine import report  # noqa: PLC0415
    from qrgraph.detection.cache import CACHE_DIR_NAME  # noqa: PLC0415
    from qrgraph.detection.stream import default_workers  # noqa: PLC0415
    from qrgraph.evaluation.health import AuditSettings  # noqa: PLC0415
    from qrgraph.io.mapfile import load_run_map  # noqa: PLC0415

    outputs = output_options(args)
    load_run_map(args.map)  # a map that would mislead is refused before any work
    options = AuditOptions(  # bad options are refused before the output folder is made
        refine=refine_options(args),
        settings=AuditSettings(
            **given(moved_min_m=args.moved_min_m, high_residual_px=args.high_residual_px)
        ),
    )
    names = tuple(dict.fromkeys((*AUDIT_OUTPUTS, *REFINE_OUTPUTS)))
    check_outputs(args.out, names, force=outputs.force)
    try:
        result = audit(
            session_inputs(args),
            map=args.map,
            options=options,
            cache_dir=args.out / CACHE_DIR_NAME,
            workers=default_workers(),
            command_line=getattr(args, "command_line", None),
        )
    except QrgraphError as err:  # what was found before the error may be its cause
        print_findings(args, err.findings)
        raise
    report(args, result.refine)
    document = result.document
    verdict = document["verdict"]
    findings = len(verdict["reasons"])
    say(args, "healthy" if verdict["healthy"] else f"needs attention: {findings} findings")
    for reason in verdict["reasons"]:
        say(args, f"  {reason}")
    for entry in document["online"]:
        rmse, top, heading = (
            "n/a" if entry[k] is None else f"{entry[k]:.3f}"
            for k in ("position_rmse_m", "position_max_m", "heading_rmse_deg")
        )
        say(
            args,
            f"online {entry['topic']}: position RMSE {rmse} m, max {top} m,"
            f" heading RMSE {heading} deg",
        )
    for path in result.write(args.out, outputs):
        say(args, f"wrote {path}")
    return 0
