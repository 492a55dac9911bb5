"""``qrgraph refine``: refine a recording and write its files (a thin layer over the API).

The outputs are checked before any work, detections are cached beside them so that an
interrupted run resumes, and the files are written once the whole run has succeeded.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from qrgraph.commands.common import (
    command_text,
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

    from qrgraph.api.refine import RefineResult


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph refine`` with the parsed ``args``.

    An output that is one of the inputs is refused first, even with ``--force``; an ``--out``
    folder the run creates is removed again if the run fails before writing into it.
    A second run into the same folder while this one runs is refused (``.qrgraph.lock``).
    """
    from qrgraph.api.outputs import REFINE_OUTPUTS  # noqa: PLC0415
    from qrgraph.io.atomic import (  # noqa: PLC0415
        output_lock,
        refuse_inputs_as_outputs,
        removed_if_unused,
    )

    refuse_inputs_as_outputs(args.out, REFINE_OUTPUTS, run_inputs(args, [args.recording]))
    with removed_if_unused(args.out), output_lock(args.out, command_text(args)):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from qrgraph.api.outputs import REFINE_OUTPUTS, check_outputs  # noqa: PLC0415
    from qrgraph.api.refine import refine  # noqa: PLC0415
    from qrgraph.detection.cache import CACHE_DIR_NAME  # noqa: PLC0415
    from qrgraph.io.mapfile import load_run_map  # noqa: PLC0415

    outputs = output_options(args)
    options = refine_options(args)  # bad options are refused before the output folder is made
    load_run_map(args.map)  # and so is a map that would mislead
    check_outputs(args.out, REFINE_OUTPUTS, force=outputs.force)
    try:
        result = refine(
            session_inputs(args),
            map=args.map,
            options=options,
            cache_dir=args.out / CACHE_DIR_NAME,
            command_line=getattr(args, "command_line", None),
        )
    except QrgraphError as err:  # what was found before the error may be its cause
        print_findings(args, err.findings)
        raise
    report(args, result)
    for path in result.write(args.out, outputs):
        say(args, f"wrote {path}")
    return 0


def report(args: argparse.Namespace, result: RefineResult) -> None:
    """What a refine run found, on the console: the counts, the map, the findings."""
    summary = result.summary
    say(
        args,
        f"refined {summary.counts['frames']} frames and {summary.counts['landmarks']}"
        f" landmarks in {summary.frame}: {summary.iterations} iterations",
    )
    if summary.map is not None:
        m = summary.map
        say(args, f"map {m['source']}: {m['landmarks']} landmarks listed, {m['seen']} seen")
    print_findings(args, summary.findings)
