"""Write the committed demo recording ``recordings/demo/`` (session.mcap + truth/).

Runs the ``demo`` scenario with a fixed seed, then checks the result: the ZBar decode rate
over the codes seen whole at >= 3 px per module, and the size on disk. Usage::

    python scripts/make_demo_recording.py [--out recordings/demo] [--seed 20240611]
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from qrgraph.detection.decoders import decode_zbar
from qrgraph.errors import QrgraphError
from qrgraph.sim.scenarios import get_scenario
from qrgraph.sim.session import DECODABLE_PX_PER_MODULE, simulate

DEMO_SEED = 20240611
REPO = Path(__file__).resolve().parent.parent
MAX_BYTES = 5_000_000


def zbar_decode_rate(out_dir: Path) -> tuple[int, int, int]:
    """(decoded, eligible, wrong): ZBar on every image against the corner truth."""
    truth = out_dir / "truth"
    payloads = {
        lid: entry["payload"]
        for lid, entry in json.loads((truth / "payloads.json").read_text()).items()
    }
    complete: dict[tuple[int, str], list[bool]] = collections.defaultdict(list)
    ppm: dict[tuple[int, str], float] = {}
    for row in csv.DictReader((truth / "corners.csv").read_text().splitlines()):
        key = (int(row["stamp_ns"]), row["camera"] + "/" + row["landmark_id"])
        complete[key].append(row["in_image"] == "1")
        ppm[key] = float(row["px_per_module"])
    decoded = eligible = wrong = 0
    with (out_dir / "session.mcap").open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages():
            if not channel.topic.endswith("/image_raw/compressed"):
                continue
            camera = channel.topic.split("/")[1]
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            image = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_GRAYSCALE)
            found = {code.payload.decode("utf-8", "replace") for code in decode_zbar(image)}
            wrong += len(found - set(payloads.values()))
            for lid, payload in payloads.items():
                key = (stamp, f"{camera}/{lid}")
                if all(complete.get(key, [False])) and ppm[key] >= DECODABLE_PX_PER_MODULE:
                    eligible += 1
                    decoded += payload in found
    return decoded, eligible, wrong


def main() -> int:
    """Simulate the demo, check it, print what was written."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=REPO / "recordings" / "demo")
    parser.add_argument("--seed", type=int, default=DEMO_SEED)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    try:
        result = simulate(get_scenario("demo"), args.out, seed=args.seed, force=True)
    except QrgraphError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(result.summary())
    decoded, eligible, wrong = zbar_decode_rate(args.out)
    rate = decoded / eligible if eligible else 0.0
    print(
        f"ZBar decodes {decoded}/{eligible} ({rate:.0%}) of the codes seen whole at"
        f" >= {DECODABLE_PX_PER_MODULE:g} px/module; {wrong} unexpected payloads"
    )
    total = sum(p.stat().st_size for p in args.out.rglob("*") if p.is_file())
    print(f"{args.out}: {total / 1e6:.2f} MB in total; {time.perf_counter() - started:.1f} s")
    ok = total <= MAX_BYTES and rate >= 0.8 and wrong == 0
    if not ok:
        print(f"error: demo check failed (size <= {MAX_BYTES / 1e6:g} MB, rate >= 80%, no wrong)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
