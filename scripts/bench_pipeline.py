"""``bench.py pipeline``: a long 30 Hz image session, detected and refined end to end, in one run.

    .venv/bin/python scripts/bench.py pipeline [--minutes 30] [--rate-hz 30] [--size 1280x720]
                                               [--tmp DIR] [--seed 0] [--pyzbar-frames 300]
                                               [--decode-passes 3] [--keep]

The session is the simulator's ``demo`` scenario with ``looped_lap``: one closed lap of the
room is rendered, and driven again and again with the same JPEG bytes at stamps one lap period
on, with odometry (and the online localization) running on with fresh noise, for about
``--minutes``. It is an MCAP recording as ``qrgraph simulate`` writes one: compressed images,
CameraInfo, odometry, tf, ``/amcl_pose``. On it, in this order and one at a time:

- **JPEG decode only**: ``cv2.imdecode`` to grey of the lap's frames (every frame the session
  holds), ``--decode-passes`` times, split over one process per core, from bytes in memory;
  frames/s of all processes together. This is the limit detection is measured against.
- **pyzbar loop**: one process, ``cv2.imdecode`` grey then ``pyzbar.decode`` (QR only) on
  ``--pyzbar-frames`` frames spread over the lap, the founding paper's decoder.
- **detect**: ``qrgraph detect REC --no-cache --workers CORES`` in a subprocess, end to end
  (start, reading, decoding, detection, writing): frames/s over its wall time.
- **refine**: ``qrgraph refine REC --out DIR`` in a subprocess, end to end with its defaults
  (one worker per core, report and refined.mcap included): wall time, CPU, peak RSS of the
  child (``os.wait4``), the per-stage ``timings_s`` of its summary.json, and the ATE of its
  trajectory against the simulator's truth (no alignment).

The goals (issue 20): detection at >= 50 % of the decode-only rate; a 30-minute session refined
end to end in <= 3 minutes and <= 2 GiB. The session is deleted afterwards unless ``--keep``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import argparse
    import multiprocessing.synchronize
    from multiprocessing.queues import Queue

_CLI = "import sys; from qrgraph.cli import main; sys.exit(main())"
_IMAGE_TOPIC = "/camera/image_raw/compressed"
_BYTES_PER_PIXEL = 0.15
"""A generous bound on the rendered JPEGs' size per pixel, for the disk check (about 0.07)."""
_SOLVE_PASSES = ("time_offset_s", "graph_s", "payload_pass_s", "odometry_pass_s",
                 "odometry_noise_s", "intrinsics_pass_s")
"""The keys of refine's ``timings_s`` that time a solve: together, the solve time."""
_GOALS = {"detect_over_decode": 0.5, "refine_wall_s": 180.0, "refine_peak_rss_mib": 2048.0}


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """The ``pipeline`` subcommand of ``bench.py``."""
    parser = sub.add_parser(
        "pipeline", help="a long looped-lap image session: decode limit, detect, refine"
    )
    parser.add_argument("--minutes", type=float, default=30.0, help="session length (min)")
    parser.add_argument("--rate-hz", type=float, default=30.0, help="camera rate")
    parser.add_argument("--size", default="1280x720", help="image size WIDTHxHEIGHT")
    parser.add_argument("--tmp", type=Path, help="folder for the session (default: system)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pyzbar-frames", type=int, default=300,
                        help="frames of the single-process pyzbar loop")
    parser.add_argument("--decode-passes", type=int, default=3,
                        help="passes of the decode-only run over the lap's frames")
    parser.add_argument("--keep", action="store_true", help="keep the session and outputs")


def run(args: argparse.Namespace) -> None:
    """Write the session, measure, print, and delete the session (unless ``--keep``)."""
    width, height = _parse_size(args.size)
    tmp = Path(tempfile.mkdtemp(prefix="bench-pipeline-", dir=args.tmp))
    try:
        _check_disk(tmp, args.minutes * 60 * args.rate_hz * width * height * _BYTES_PER_PIXEL)
        figures = _measure(args, tmp, width, height)
    finally:
        if args.keep:
            print(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    _print(figures)


def _parse_size(size: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError as err:
        msg = f"--size must be WIDTHxHEIGHT, for example 1280x720, found {size!r}"
        raise SystemExit(msg) from err
    return width, height


def _check_disk(folder: Path, need_bytes: float) -> None:
    free = shutil.disk_usage(folder).free
    if free < 1.5 * need_bytes:
        msg = (f"{folder}: {free / 2**30:.1f} GiB free, the session needs up to"
               f" {need_bytes / 2**30:.1f} GiB (and outputs); pass --tmp on a larger disk")
        raise SystemExit(msg)


def _measure(args: argparse.Namespace, tmp: Path, width: int, height: int) -> dict[str, Any]:
    from qrgraph.detection.stream import default_workers  # noqa: PLC0415
    from qrgraph.sim.scenarios import get_scenario  # noqa: PLC0415
    from qrgraph.sim.session import simulate  # noqa: PLC0415

    cores = default_workers()
    scenario = replace(
        get_scenario("demo", duration_s=args.minutes * 60, camera_rate_hz=args.rate_hz,
                     width_px=width, height_px=height),
        looped_lap=True,
    )
    print(f"pipeline: simulating {args.minutes:g} min of the demo room at {args.rate_hz:g} Hz,"
          f" {width}x{height}, looped lap, in {tmp}", flush=True)
    sim = simulate(scenario, tmp / "session", seed=args.seed)
    print(sim.summary(), flush=True)
    recording = sim.recording_path
    lap = _lap_jpegs(recording, sim.rendered_frames)
    figures: dict[str, Any] = {
        "session": {
            "minutes": round(sim.duration_s / 60, 2), "rate_hz": args.rate_hz,
            "size": f"{width}x{height}", "frames": sim.frame_count, "laps": sim.laps,
            "frames_per_lap": len(lap), "recording_gib": round(sim.recording_bytes / 2**30, 2),
            "jpeg_kib": round(sum(map(len, lap)) / len(lap) / 1024, 1),
            "simulate_s": round(sim.elapsed_s, 1), "cores": cores,
        },
    }
    print(f"decode only: {args.decode_passes} passes over {len(lap)} frames, {cores} processes",
          flush=True)
    figures["decode"] = _decode_rate(lap, cores, args.decode_passes)
    print(f"pyzbar loop: {args.pyzbar_frames} frames, 1 process", flush=True)
    figures["pyzbar"] = _pyzbar_loop(lap, args.pyzbar_frames)
    print(f"qrgraph detect --workers {cores} --no-cache: {sim.frame_count} frames", flush=True)
    figures["detect"] = _detect(recording, tmp / "detect", cores, sim.frame_count)
    print("qrgraph refine", flush=True)
    figures["refine"] = _refine(recording, tmp / "refine", sim.truth_dir)
    decode, cores = figures["decode"], figures["session"]["cores"]
    figures["ratios_to_decode"] = {
        "detect": round(figures["detect"]["fps"] / decode["fps"], 3),
        "pyzbar_loop": round(figures["pyzbar"]["fps"] / decode["fps"], 3),
        # by CPU time per frame: what the same cores would give if nothing else ran
        "detect_by_cpu": round(decode["cpu_ms_per_frame"] / figures["detect"]["cpu_ms_per_frame"],
                               3),
        "pyzbar_loop_by_cpu": round(
            decode["cpu_ms_per_frame"] / (cores * figures["pyzbar"]["cpu_ms_per_frame"]), 3
        ),
    }
    return figures


def _lap_jpegs(recording: Path, frames: int) -> list[bytes]:
    """The JPEG bytes of the session's first ``frames`` images: the lap every later one repeats."""
    from qrgraph.io.recording import open_recording  # noqa: PLC0415

    out: list[bytes] = []
    for message in open_recording(recording).messages([_IMAGE_TOPIC]):
        out.append(bytes(message.message.data))
        if len(out) == frames:
            break
    return out


def _decode_worker(jpegs: list[bytes], passes: int, barrier: multiprocessing.synchronize.Barrier,
                   results: Queue[tuple[float, float]]) -> None:
    """Decode ``jpegs`` to grey ``passes`` times once all workers are ready.

    Puts the wall and CPU seconds it took.
    """
    import cv2  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415

    cv2.setNumThreads(1)
    cv2.imdecode(np.frombuffer(jpegs[0], np.uint8), cv2.IMREAD_GRAYSCALE)
    barrier.wait()
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(passes):
        for jpeg in jpegs:
            cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    results.put((time.perf_counter() - start, time.process_time() - cpu))


def _decode_rate(jpegs: list[bytes], processes: int, passes: int) -> dict[str, float]:
    """Frames/s of ``processes`` processes decoding their share of ``jpegs`` together.

    Also their CPU time per frame, which the other sessions on a shared machine move less.
    """
    import multiprocessing  # noqa: PLC0415

    ctx = multiprocessing.get_context("spawn")
    barrier = ctx.Barrier(processes)
    results: Queue[tuple[float, float]] = ctx.Queue()
    workers = [ctx.Process(target=_decode_worker,
                           args=(jpegs[p::processes], passes, barrier, results))
               for p in range(processes)]
    for worker in workers:
        worker.start()
    times = [results.get() for _ in workers]
    for worker in workers:
        worker.join()
    frames = passes * len(jpegs)
    return {"frames": frames, "fps": round(frames / max(wall for wall, _ in times), 1),
            "cpu_ms_per_frame": round(1000 * sum(cpu for _, cpu in times) / frames, 3)}


def _pyzbar_loop(jpegs: list[bytes], frames: int) -> dict[str, float]:
    """The founding paper's per-frame loop: JPEG to grey, then ZBar, in one process."""
    import cv2  # noqa: PLC0415
    import numpy as np  # noqa: PLC0415
    from pyzbar import pyzbar  # noqa: PLC0415

    step = max(1, len(jpegs) // max(frames, 1))
    sample = [jpegs[i % len(jpegs)] for i in range(0, step * frames, step)]
    start, cpu = time.perf_counter(), time.process_time()
    codes = 0
    for jpeg in sample:
        grey = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
        codes += len(pyzbar.decode(grey, symbols=[pyzbar.ZBarSymbol.QRCODE]))
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    return {"frames": len(sample), "fps": round(len(sample) / elapsed, 1),
            "cpu_ms_per_frame": round(1000 * cpu / len(sample), 3),
            "codes_per_frame": round(codes / len(sample), 3)}


def _tree_rss_kib(pid: int) -> int:
    """The summed RSS of process ``pid`` and its descendants now (0 once they are gone)."""
    total, todo = 0, [pid]
    while todo:
        current = todo.pop()
        try:
            status = Path(f"/proc/{current}/status").read_text()
            for task in Path(f"/proc/{current}/task").iterdir():
                todo.extend(int(c) for c in (task / "children").read_text().split())
        except (FileNotFoundError, ProcessLookupError, ValueError):
            continue
        for line in status.splitlines():
            if line.startswith("VmRSS:"):
                total += int(line.split()[1])
    return total


def _run_cli(args: list[str]) -> dict[str, Any]:
    """Run ``qrgraph ARGS`` in a child: wall time, CPU and peak RSS.

    ``peak_rss_mib`` is ``os.wait4``'s (the largest one process of the child's tree reached,
    as ``bench.py scale`` measures); ``peak_tree_rss_mib`` the largest sum over the child and
    its worker processes, sampled every 0.2 s; ``rss_timeline_mib`` that sum every 10 s
    (seconds from the start, MiB), to tell which stage holds the memory.
    """
    started = time.perf_counter()
    samples: list[tuple[float, int]] = []
    with tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen([sys.executable, "-c", _CLI, *args],  # noqa: S603
                                stdout=subprocess.DEVNULL, stderr=err, text=True)
        done = threading.Event()

        def sample() -> None:
            while not done.wait(0.2):
                samples.append((time.perf_counter() - started, _tree_rss_kib(proc.pid)))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - started
        done.set()
        sampler.join()
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        if proc.returncode != 0:
            msg = f"qrgraph exited with {proc.returncode}: {err.read().strip().splitlines()[-3:]}"
            raise SystemExit(msg)
    peak_s, peak_kib = max(samples, key=lambda sample: sample[1], default=(0.0, 0))
    timeline, every_s = [], 10.0
    for t, kib in samples:
        if t >= every_s * len(timeline):
            timeline.append((round(t), round(kib / 1024)))
    return {"wall_s": round(wall, 1), "cpu_s": round(usage.ru_utime + usage.ru_stime, 1),
            "peak_rss_mib": round(usage.ru_maxrss / 1024),
            "peak_tree_rss_mib": round(peak_kib / 1024), "peak_tree_at_s": round(peak_s, 1),
            "rss_timeline_mib": timeline}


def _detect(recording: Path, out: Path, workers: int, frames: int) -> dict[str, Any]:
    row = _run_cli(["detect", str(recording), "--out", str(out), "--no-cache",
                    "--workers", str(workers)])
    summary = json.loads((out / "detections.summary.json").read_text())
    return {**row, "fps": round(frames / row["wall_s"], 1),
            "cpu_ms_per_frame": round(1000 * row["cpu_s"] / frames, 3),
            "codes_per_frame": round(summary["codes_found"] / frames, 3),
            "detections_per_frame": round(summary["detections"] / frames, 3)}


def _refine(recording: Path, out: Path, truth_dir: Path) -> dict[str, Any]:
    import qrgraph  # noqa: PLC0415

    row = _run_cli(["refine", str(recording), "--out", str(out)])
    summary = json.loads((out / "summary.json").read_text())
    evaluation = qrgraph.evaluate(out / "trajectory.tum", truth_dir / "trajectory.tum")
    assert evaluation.trajectory is not None
    timings = summary["timings_s"]
    return {**row, "iterations": summary["solver"]["iterations"],
            "solve_s": round(sum(timings.get(k, 0.0) for k in _SOLVE_PASSES), 2),
            "ate_m": round(evaluation.trajectory.ate_m.rmse, 4),
            "timings_s": {k: round(v, 2) for k, v in summary["timings_s"].items()}}


def _print(figures: dict[str, Any]) -> None:
    session, refine, detect = figures["session"], figures["refine"], figures["detect"]
    decode, pyzbar, ratios = figures["decode"], figures["pyzbar"], figures["ratios_to_decode"]
    cores = session["cores"]
    print(f"session: {json.dumps(session)}")
    print("| | frames/s | of the decode limit | CPU per frame | of the limit, by CPU |")
    print("|---|---|---|---|---|")
    print(f"| JPEG decode only (`cv2.imdecode` grey, {cores} processes) | {decode['fps']:,.0f} |"
          f" 1 | {decode['cpu_ms_per_frame']:.2f} ms | 1 |")
    print(f"| `qrgraph detect --workers {cores} --no-cache` | {detect['fps']:,.0f} |"
          f" {ratios['detect']:.2f} | {detect['cpu_ms_per_frame']:.2f} ms |"
          f" {ratios['detect_by_cpu']:.2f} |")
    print(f"| pyzbar loop (1 process, {pyzbar['frames']} frames) | {pyzbar['fps']:,.0f} |"
          f" {ratios['pyzbar_loop']:.2f} | {pyzbar['cpu_ms_per_frame']:.2f} ms |"
          f" {ratios['pyzbar_loop_by_cpu']:.2f} |")
    print(f"detect: {json.dumps(detect)}")
    print(f"pyzbar: {json.dumps(pyzbar)}")
    print(f"refine: {json.dumps(refine)}")
    t = refine["timings_s"]
    rest = refine["wall_s"] - sum(t.get(k, 0.0) for k in ("open_s", "input_hash_s", "read_s"))
    print(f"refine: read and detect (read_s) {t['read_s']:.1f} s, solve (all passes)"
          f" {refine['solve_s']:.1f} s, the rest (start, problem, outputs, report)"
          f" {rest - refine['solve_s']:.1f} s of {refine['wall_s']:.1f} s")
    peak = max(refine["peak_rss_mib"], refine["peak_tree_rss_mib"])
    checks = {
        "detect >= 50 % of decode": ratios["detect"] >= _GOALS["detect_over_decode"],
        f"refine <= {_GOALS['refine_wall_s']:.0f} s": refine["wall_s"] <= _GOALS["refine_wall_s"],
        "refine <= 2 GiB": peak <= _GOALS["refine_peak_rss_mib"],
    }
    print("goals: " + ", ".join(f"{k}: {'met' if v else 'not met'}" for k, v in checks.items()))
    print(json.dumps(figures))
