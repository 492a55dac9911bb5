"""``qrgraph audit``: refine, audit the deployment, and write both sets of files."""

from __future__ import annotations

from typing import TYPE_CHECKING

from qrgraph.commands.common import (
    given,
    output_options,
    print_findings,
    refine_options,
    say,
    session_inputs,
)
from qrgraph.errors import QrgraphError

if TYPE_CHECKING:
    import argparse


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph audit`` with the parsed ``args``.

    An output that is one of the inputs is refused first, even with ``--force``; an ``--out``
    folder the run creates is removed again if the run fails before writing into it.
    A second run into the same folder while this one runs is refused (``.qrgraph.lock``).
    """
    from qrgraph.api.audit import AUDIT_OUTPUTS  # noqa: PLC0415
    from qrgraph.api.outputs import REFINE_OUTPUTS  # noqa: PLC0415
    from qrgraph.commands.common import command_text, run_inputs  # noqa: PLC0415
    from qrgraph.io.atomic import (  # noqa: PLC0415
        output_lock,
        refuse_inputs_as_outputs,
        removed_if_unused,
    )

    names = (*AUDIT_OUTPUTS, *REFINE_OUTPUTS)
    refuse_inputs_as_outputs(args.out, names, run_inputs(args, [args.recording]))
    with removed_if_unused(args.out), output_lock(args.out, command_text(args)):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from qrgraph.api.audit import AUDIT_OUTPUTS, AuditOptions, audit  # noqa: PLC0415
    from qrgraph.api.outputs import REFINE_OUTPUTS, check_outputs  # noqa: PLC0415
    from qrgraph.commands.refine import report  # noqa: PLC0415
    from qrgraph.detection.cache import CACHE_DIR_NAME  # noqa: PLC0415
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
