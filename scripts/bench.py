"""Benchmarks of qrgraph's stages: speed and peak memory, measured in one run.

    .venv/bin/python scripts/bench.py read [--frames 3000] [--repeats 3]
    .venv/bin/python scripts/bench.py simulate [--frames 30] [--repeats 3]

Each case runs in a fresh subprocess so that its peak RSS is its own. Times are medians over
the repeats; quote them together with ratios from the same run, since the machine is shared.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _write_synthetic(path: Path, frames: int) -> None:
    """A session of ``frames`` 640x480 JPEG frames at 10 Hz and odometry at 50 Hz."""
    import cv2  # noqa: PLC0415

    from qrgraph.io.writer import RecordingWriter  # noqa: PLC0415

    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (480, 640), dtype=np.uint8)
    base = cv2.GaussianBlur(base, (0, 0), 3)
    t0 = 1_700_000_000_000_000_000
    with RecordingWriter(path, force=True) as writer:
        for i in range(frames * 5):
            T = np.eye(4)
            T[0, 3] = 0.01 * i
            writer.write_odometry("/odom", t0 + i * 20_000_000, "odom", "base_link", T)
            if i % 5 == 0:
                image = np.roll(base, i, axis=1)
                writer.write_compressed_image(
                    "/camera/image_raw/compressed", t0 + i * 20_000_000, "camera", image
                )


def _case_read(path: Path) -> dict[str, float]:
    from qrgraph.io.recording import open_recording  # noqa: PLC0415
    from qrgraph.io.ros import decode_image  # noqa: PLC0415

    start = time.perf_counter()
    recording = open_recording(path)
    opened = time.perf_counter()
    messages = images = 0
    for message in recording.messages():
        messages += 1
        if message.msg_type == "sensor_msgs/msg/CompressedImage":
            decode_image(message.message, message.msg_type, message.topic)
            images += 1
    done = time.perf_counter()
    return {
        "open_s": opened - start,
        "stream_s": done - opened,
        "messages": messages,
        "images": images,
        "messages_per_s": messages / (done - opened),
        "peak_rss_mib": _peak_rss_mib(),
    }


def _case_simulate(frames: int, out: Path) -> dict[str, float]:
    from qrgraph.sim.scenarios import get_scenario  # noqa: PLC0415
    from qrgraph.sim.session import simulate  # noqa: PLC0415

    rate_hz = 5.0
    scenario = get_scenario("demo", duration_s=frames / rate_hz, camera_rate_hz=rate_hz)
    start = time.perf_counter()
    simulate(scenario, out, seed=0, force=True)
    elapsed = time.perf_counter() - start
    return {"frames": frames, "s": elapsed, "ms_per_frame": 1000 * elapsed / frames,
            "peak_rss_mib": _peak_rss_mib()}


def _run_case(args: list[str]) -> dict[str, float]:
    out = subprocess.run(  # noqa: S603 (runs this script itself)
        [sys.executable, __file__, "_case", *args], capture_output=True, text=True, check=True
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def _median_table(rows: list[dict[str, float]]) -> dict[str, float]:
    return {key: statistics.median(row[key] for row in rows) for key in rows[0]}


def main() -> None:
    """Parse arguments and run one benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="bench", required=True)
    read = sub.add_parser("read", help="stream and decode a synthetic recording")
    read.add_argument("--frames", type=int, default=3000)
    read.add_argument("--repeats", type=int, default=3)
    sim = sub.add_parser("simulate", help="render the demo scenario")
    sim.add_argument("--frames", type=int, default=30)
    sim.add_argument("--repeats", type=int, default=3)
    case = sub.add_parser("_case")
    case.add_argument("kind")
    case.add_argument("arg")
    case.add_argument("out", nargs="?")
    args = parser.parse_args()

    if args.bench == "_case":
        if args.kind == "read":
            result = _case_read(Path(args.arg))
        else:
            result = _case_simulate(int(args.arg), Path(args.out))
        print(json.dumps(result))
        return

    with tempfile.TemporaryDirectory() as tmp:
        if args.bench == "read":
            path = Path(tmp) / "synthetic.mcap"
            _write_synthetic(path, args.frames)
            size_mib = path.stat().st_size / 2**20
            rows = [_run_case(["read", str(path)]) for _ in range(args.repeats)]
            print(f"read: {args.frames} JPEG frames 640x480 + odometry at 50 Hz, "
                  f"{size_mib:.1f} MiB, median of {args.repeats}")
        else:
            rows = [_run_case(["simulate", str(args.frames), str(Path(tmp) / f"s{i}")])
                    for i in range(args.repeats)]
            print(f"simulate: demo scenario, {args.frames} frames, median of {args.repeats}")
    for key, value in _median_table(rows).items():
        print(f"  {key:>16}: {value:.4g}")


if __name__ == "__main__":
    main()
