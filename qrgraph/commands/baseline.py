"""``qrgraph baseline``: the founding paper's per-frame method, written like refine's trajectory."""

from __future__ import annotations

from typing import TYPE_CHECKING

from qrgraph.commands.common import guarded_out, print_findings, run_inputs, say, session_inputs

if TYPE_CHECKING:
    import argparse


def run(args: argparse.Namespace) -> int:
    """Run ``qrgraph baseline`` with the parsed ``args``.

    The output folder is guarded (:func:`~qrgraph.commands.common.guarded_out`).
    """
    from qrgraph.api.baseline import BASELINE_OUTPUTS  # noqa: PLC0415

    with guarded_out(args, args.out, BASELINE_OUTPUTS, run_inputs(args, [args.recording])):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from qrgraph.api.baseline import BASELINE_OUTPUTS, baseline  # noqa: PLC0415
    from qrgraph.api.outputs import check_outputs  # noqa: PLC0415
    from qrgraph.io.mapfile import load_run_map  # noqa: PLC0415

    load_run_map(args.map)  # a map that would mislead is refused before any work
    check_outputs(args.out, BASELINE_OUTPUTS, force=args.force)
    result = baseline(session_inputs(args), map=args.map, pnp=args.pnp, decoder=args.decoder)
    stats = result.stats
    say(
        args,
        f"baseline (Li, Yu and Sheng 2023): {len(result.trajectory)} poses from {stats.frames}"
        f" frames with codes, {stats.codes_used} codes used, skipped {stats.skipped or 'none'}",
    )
    print_findings(args, result.findings)
    for reason in result.rejected_payloads:
        say(args, f"warning: {reason}")
    for path in result.write(args.out, force=True):
        say(args, f"wrote {path}")
    return 0
