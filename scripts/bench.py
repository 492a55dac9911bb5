"""Benchmarks of qrgraph's stages: speed and peak memory, measured in one run.

    .venv/bin/python scripts/bench.py read [--frames 3000] [--repeats 3] [--storage mcap sqlite3]
    .venv/bin/python scripts/bench.py simulate [--frames 30] [--repeats 3]
    .venv/bin/python scripts/bench.py solve [--frames 1000 10000 50000] [--landmarks 20]
    .venv/bin/python scripts/bench.py detect [--frames 200] [--long-frames 1000] [--repeats 3]
    .venv/bin/python scripts/bench.py detect --what decoders|accuracy|photos [--frames N]
    .venv/bin/python scripts/bench.py detect --what accuracy [--frames 200] [--seed-offset 0]
    .venv/bin/python scripts/bench.py detect --what jpeg [--frames 20] [--repeats 5]
    .venv/bin/python scripts/bench.py scale [--frames 27000 216000] [--rate-hz 30]
    .venv/bin/python scripts/bench.py motion [--frames 2000] [--repeats 3]
    .venv/bin/python scripts/bench.py pipeline [--minutes 30] [--rate-hz 30] [--size 1280x720]

``read --storage mcap sqlite3`` also reads the session as a rosbag2 Humble ``.db3`` file (written
by the tests' ``write_humble_bag``), alternating with the MCAP file, and gives the ratio.

``detect`` measures frames/s per stage (read, JPEG decode, decode, order and refine, end to
end) on rendered 640x480 and 1280x720 JPEG sessions with 2-4 codes per frame, and end to end
with 1 and 2 worker processes on a longer session, with the CPU time of the main process
and of the workers per frame. ``--what
decoders`` compares the decoders' speed and recall on rendered frames, ``--what accuracy``
measures corner error against the renderer's truth per px-per-module and viewing-angle bin
(``--seed-offset`` renders another sample) and says why each missed view at >= 3 px per
module and <= 60 deg was missed, ``--what photos`` counts exact decodes on the real
photos in tests/data/qr_photos, and ``--what jpeg`` times the JPEG decoders that are
installed (OpenCV, and PyTurboJPEG, simplejpeg, Pillow if importable) to grey on the rendered
frames, grey and colour, and checks that they give OpenCV's pixels.

``scale`` writes a long synthetic session (the ``solve`` ring, recorded as AprilTag detections
at ``--rate-hz`` with odometry, so no image is rendered) and runs ``qrgraph refine`` on it in a
subprocess: wall time, the stage timings of its summary, and its peak RSS.

``motion`` measures the cost of ``--motion-prior`` (:mod:`qrgraph.graph.motion`): ``solve()``
of the ``solve`` ring without odometry, and ``refine`` of the TagSLAM sessions without
odometry (test_1, test_16, test_17), each with the prior off and on, interleaved.

``pipeline`` (``scripts/bench_pipeline.py``) renders one lap of the demo room, drives it for
``--minutes`` at ``--rate-hz`` with the same frames, and measures on it the JPEG-decode-only
rate, a pyzbar loop, ``qrgraph detect`` and ``qrgraph refine`` end to end.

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

# The synthetic sessions are a test fixture (tests/synthetic.py), not library code: the
# repository root goes on the path so that ``tests.synthetic`` imports (``python
# scripts/bench.py`` puts only scripts/ on it; each case's subprocess runs this file again).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench_pipeline  # beside this file: the script's folder is on the path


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


def _case_sqlite3_copy(source: Path, folder: Path) -> dict[str, float]:
    """Write a Humble-layout copy of ``source`` in ``folder``, by the tests' own writer.

    It runs as a case so that the writer's memory stays out of the benchmark's process, whose
    peak RSS the read cases would inherit.
    """
    import importlib.util  # noqa: PLC0415

    tests = Path(__file__).parents[1] / "tests" / "io" / "test_sqlite_bags.py"
    spec = importlib.util.spec_from_file_location("test_sqlite_bags", tests)
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    path = module.write_humble_bag(source, folder, metadata=False) / "bag_0.db3"
    return {"size_mib": path.stat().st_size / 2**20}


def _bench_read(args: argparse.Namespace) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        paths = {"mcap": Path(tmp) / "synthetic.mcap"}
        _write_synthetic(paths["mcap"], args.frames)
        if "sqlite3" in args.storage:
            _run_case(["sqlite3", str(paths["mcap"]), str(Path(tmp) / "db3")])
            paths["sqlite3"] = Path(tmp) / "db3" / "bag_0.db3"
        runs: dict[str, list[dict[str, float]]] = {name: [] for name in args.storage}
        for _ in range(args.repeats):  # alternated, so that both see the same machine load
            for name in args.storage:
                runs[name].append(_run_case(["read", str(paths[name])]))
        for name in args.storage:
            print(f"read {name}: {args.frames} JPEG frames 640x480 + odometry at 50 Hz, "
                  f"{paths[name].stat().st_size / 2**20:.1f} MiB, median of {args.repeats}")
            for key, value in _median_table(runs[name]).items():
                print(f"  {key:>16}: {value:.4g}")
    if len(runs) == 2:
        sqlite3, mcap = (_median_table(runs[name])["stream_s"] for name in ("sqlite3", "mcap"))
        print(f"stream_s sqlite3/mcap: {sqlite3 / mcap:.3f}")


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


# --------------------------------------------------------------------------- detect

_SIZES = {"640x480": (640, 480), "1280x720": (1280, 720)}
_LENS_D = (-0.11, 0.045, 0.0006, -0.0004, -0.008)


def _camera(width: int, height: int):  # noqa: ANN202
    from qrgraph.sim.scene import make_calibration  # noqa: PLC0415

    return make_calibration(
        "camera", width_px=width, height_px=height, hfov_deg=70.0, D=_LENS_D,
        principal_offset_px=(3.1, -2.4),
    )


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    import cv2  # noqa: PLC0415

    rotation, _ = cv2.Rodrigues(np.asarray(axis, dtype=np.float64) * angle)
    return np.asarray(rotation)


def _scene_frame(rng, cal, rays, *, n_codes, ppm_range, angle_range_deg, jpeg_quality=85):  # noqa: ANN001, ANN202
    """A rendered JPEG frame with ``n_codes`` codes, and each code's (id, LabelView)."""
    import cv2  # noqa: PLC0415

    from qrgraph.geometry import make_T, rot_z  # noqa: PLC0415
    from qrgraph.sim.render import (  # noqa: PLC0415
        Photometry,
        PlacedLabel,
        finish_image,
        label_view,
        qr_label_texture,
        render_labels,
    )

    facing = np.diag([1.0, -1.0, -1.0])
    placed, truth, boxes = [], [], []
    for _ in range(60 * n_codes):
        if len(placed) == n_codes:
            break
        landmark_id = str(int(rng.integers(1, 100_000)))
        size_m = float(rng.uniform(0.12, 0.2))
        payload = json.dumps({"id": int(landmark_id), "x": round(float(rng.uniform(0, 20)), 2),
                              "y": round(float(rng.uniform(0, 20)), 2), "z": 0.8,
                              "yaw": 90, "size": round(size_m, 3)}, separators=(",", ":"))
        texture = qr_label_texture(payload, size_m)
        ppm = rng.uniform(*ppm_range)
        angle = np.radians(rng.uniform(*angle_range_deg))
        depth = cal.fx * size_m / (texture.modules * ppm) * np.cos(angle)
        u, v = rng.uniform(0.1, 0.9) * cal.width_px, rng.uniform(0.1, 0.9) * cal.height_px
        centre = depth * np.array([(u - cal.cx) / cal.fx, (v - cal.cy) / cal.fy, 1.0])
        phi = rng.uniform(0, 2 * np.pi)
        tilt = _axis_rotation(np.array([np.cos(phi), np.sin(phi), 0.0]), angle)
        T = make_T(tilt @ facing @ rot_z(rng.uniform(0, 2 * np.pi)), centre)
        view = label_view(cal, T, size_m, texture.modules, r_limit=rays.fov_limit)
        if view is None or not view.in_image.all():
            continue
        margin = 6 * view.px_per_module
        box = (*(view.corners_px.min(axis=0) - margin), *(view.corners_px.max(axis=0) + margin))
        if any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3]
               for b in boxes):
            continue
        boxes.append(box)
        placed.append(PlacedLabel(T_cam_landmark=T, texture=texture, gain=rng.uniform(0.85, 1.0),
                                  gradient_x=rng.uniform(-0.1, 0.1)))
        truth.append((landmark_id, view))
    radiance = (0.4 + 0.08 * rng.standard_normal((cal.height_px, cal.width_px))).astype(np.float32)
    radiance = np.asarray(cv2.GaussianBlur(radiance, (0, 0), 5), dtype=np.float32)
    render_labels(rays, radiance, placed)
    photometry = Photometry(gain=0.95, defocus_sigma_px=0.5, read_noise_dn=1.2,
                            shot_noise_dn=0.04, vignetting=0.2,
                            motion_blur_px=tuple(rng.uniform(-0.8, 0.8, 2)))
    image = finish_image(rays, radiance, photometry, rng)
    _, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    return bytes(jpeg), truth


def _render_frames(size: str, frames: int, seed: int, hard: bool = False):  # noqa: ANN202
    from qrgraph.sim.render import build_camera_rays  # noqa: PLC0415

    cal = _camera(*_SIZES[size])
    rays = build_camera_rays(cal, supersampling=2)
    rng = np.random.default_rng(seed)
    ppm, angles = ((1.8, 3.0), (0.0, 70.0)) if hard else ((3.0, 8.0), (0.0, 55.0))
    out = [_scene_frame(rng, cal, rays, n_codes=int(rng.integers(2, 5)), ppm_range=ppm,
                        angle_range_deg=angles)
           for _ in range(frames)]
    return cal, out


def _write_detect_sessions(size: str, frames: dict[Path, int], distinct: int = 20) -> None:
    """Sessions of ``frames[path]`` rendered JPEG frames at 10 Hz, ``distinct`` renders cycled.

    Every session cycles the same renders.
    """
    from qrgraph.io.writer import RecordingWriter  # noqa: PLC0415

    cal, rendered = _render_frames(size, min(max(frames.values()), distinct), seed=1)
    t0 = 1_700_000_000_000_000_000
    for path, count in frames.items():
        with RecordingWriter(path, force=True) as writer:
            writer.write_camera_info("/camera/camera_info", t0, cal)
            for i in range(count):
                jpeg = rendered[i % len(rendered)][0]
                stamp = t0 + i * 100_000_000
                writer.write("/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                             {"header": {"stamp": {"sec": stamp // 10**9,
                                                   "nanosec": stamp % 10**9},
                                         "frame_id": "camera_optical_frame"},
                              "format": "jpeg", "data": jpeg}, stamp)


def _run_detect_timed(path: Path, decoder: str, workers: int) -> tuple[float, float, float]:
    """Wall time (s) of ``run_detect`` into a fresh folder, and CPU time (s) meanwhile.

    The CPU times are those of this process and of its worker processes.
    """
    from qrgraph.commands.detect import run_detect  # noqa: PLC0415

    def cpu(who: int) -> float:
        usage = resource.getrusage(who)
        return usage.ru_utime + usage.ru_stime

    # a fresh output folder for each run, so that no run reads another's cached detections
    with tempfile.TemporaryDirectory() as tmp:
        start, own, children = time.perf_counter(), cpu(resource.RUSAGE_SELF), cpu(
            resource.RUSAGE_CHILDREN)
        run_detect(path, Path(tmp), decoder=decoder, progress=False,  # type: ignore[arg-type]
                   workers=workers)
        return (time.perf_counter() - start, cpu(resource.RUSAGE_SELF) - own,
                cpu(resource.RUSAGE_CHILDREN) - children)


def _case_detect(path: Path, decoder: str, long_path: Path) -> dict[str, float]:
    from qrgraph.detection.decoders import decode  # noqa: PLC0415
    from qrgraph.detection.frame import detect_frame  # noqa: PLC0415
    from qrgraph.io.recording import open_recording  # noqa: PLC0415
    from qrgraph.io.ros import decode_image  # noqa: PLC0415
    from qrgraph.io.session import discover  # noqa: PLC0415

    recording = open_recording(path)
    cal = discover(recording).cameras[0].calibration
    # load the compiled kernels (numba's cache on disk) and zxing-cpp before timing
    first = next(iter(recording.messages(["/camera/image_raw/compressed"])))
    detect_frame(decode_image(first.message, first.msg_type, first.topic), stamp_ns=0,
                 camera="c", decoder=decoder, calibration=cal)  # type: ignore[arg-type]
    start = time.perf_counter()
    messages = list(recording.messages(["/camera/image_raw/compressed"]))
    read = time.perf_counter()
    images = [decode_image(m.message, m.msg_type, m.topic) for m in messages]
    decoded = time.perf_counter()
    codes = sum(len(decode(image, decoder)) for image in images)  # type: ignore[arg-type]
    detected = time.perf_counter()
    detections = sum(len(detect_frame(image, stamp_ns=0, camera="c", decoder=decoder,  # type: ignore[arg-type]
                                      calibration=cal).detections) for image in images)
    full = time.perf_counter()
    one, _, _ = _run_detect_timed(path, decoder, workers=1)
    two, _, _ = _run_detect_timed(path, decoder, workers=2)
    # the long session amortizes the start of the two spawned workers (about 2 s)
    n_long = open_recording(long_path).topics["/camera/image_raw/compressed"].message_count
    long_one, _, _ = _run_detect_timed(long_path, decoder, workers=1)
    long_two, main_cpu, workers_cpu = _run_detect_timed(long_path, decoder, workers=2)
    n = len(images)
    return {
        "frames": n,
        "read_fps": n / (read - start),
        "jpeg_decode_fps": n / (decoded - read),
        "decode_fps": n / (detected - decoded),
        "order_refine_ms_per_frame": 1000 * ((full - detected) - (detected - decoded)) / n,
        "detect_frame_fps": n / (full - detected),
        # what one process could reach if ordering and refinement cost nothing
        "jpeg_decode_plus_decode_fps": n / ((decoded - read) + (detected - decoded)),
        "end_to_end_fps": n / one,
        "end_to_end_2_workers_fps": n / two,
        "long_session_frames": n_long,
        "long_end_to_end_fps": n_long / long_one,
        "long_end_to_end_2_workers_fps": n_long / long_two,
        # CPU per frame of the 2-worker run: the main process (read, hand out, write) and
        # the workers (JPEG decode and detect_frame, worker start included)
        "long_2_workers_main_cpu_ms_per_frame": 1000 * main_cpu / n_long,
        "long_2_workers_workers_cpu_ms_per_frame": 1000 * workers_cpu / n_long,
        "codes_per_frame": codes / n,
        "detections_per_frame": detections / n,
        "peak_rss_mib": _peak_rss_mib(),
    }


def _match(truth, found):  # noqa: ANN001, ANN202
    """Per true code: the outline (4, 2) of the found code with its id near it, or None.

    Near means the outline's centre lies within a quarter of the symbol's size of the true
    centre; the decoders' corners themselves are not judged here (see --what accuracy).
    """
    out = []
    for landmark_id, view in truth:
        centre = view.corners_px.mean(axis=0)
        size = float(np.ptp(view.corners_px, axis=0).max())
        hit = None
        for f_id, corners in found:
            if f_id == landmark_id and np.hypot(*(corners.mean(axis=0) - centre)) < 0.25 * size:
                hit = corners
        out.append(hit)
    return out


def _bench_decoders(frames: int) -> None:
    import cv2  # noqa: PLC0415

    from qrgraph.detection.decoders import decode  # noqa: PLC0415
    from qrgraph.detection.payload import parse_payload  # noqa: PLC0415

    print(f"decoders: {frames} rendered 1280x720 JPEG frames with 2-4 codes per set; "
          "decode only (no ordering or refinement)")
    print("| frames | decoder | ms per frame | codes found | wrong payloads |")
    print("|---|---|---|---|---|")
    for label, hard in (("easy: 3-8 px/module, <= 55 deg", False),
                        ("hard: 1.8-3 px/module, <= 70 deg", True)):
        _, rendered = _render_frames("1280x720", frames, seed=7 if hard else 3, hard=hard)
        images = [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_GRAYSCALE)
                  for j, _ in rendered]
        total = sum(len(t) for _, t in rendered)
        for decoder in ("zxing", "zbar", "opencv", "auto", "all"):
            hits = wrong = 0
            start = time.perf_counter()
            results = [decode(image, decoder) for image in images]  # type: ignore[arg-type]
            elapsed = time.perf_counter() - start
            for (_, truth), codes in zip(rendered, results, strict=True):
                ids = {t[0] for t in truth}
                found = []
                for code in codes:
                    try:
                        landmark_id = parse_payload(code.payload).landmark_id
                    except Exception:  # noqa: BLE001
                        landmark_id = None
                    wrong += landmark_id not in ids
                    found.append((landmark_id, code.polygon_px))
                hits += sum(m is not None for m in _match(truth, found))
            print(f"| {label} | {decoder} | {1000 * elapsed / len(images):.1f} | "
                  f"{hits}/{total} ({100 * hits / total:.1f}%) | {wrong} |")


def _bench_accuracy(frames: int, seed_offset: int = 0) -> None:
    import cv2  # noqa: PLC0415

    from qrgraph.detection.frame import detect_frame  # noqa: PLC0415
    from qrgraph.detection.payload import parse_payload  # noqa: PLC0415

    rows = []
    why: dict[str, int] = {}
    for size, hard, seed in (("640x480", False, 11), ("640x480", True, 12),
                             ("1280x720", False, 13)):
        cal, rendered = _render_frames(size, frames, seed=seed + seed_offset, hard=hard)
        for jpeg, truth in rendered:
            image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
            result = detect_frame(image, stamp_ns=0, camera="c", calibration=cal)
            found = {d.landmark_id: d for d in result.detections}
            rejected = {}
            for rejection in result.rejections:
                try:
                    rejected[parse_payload(rejection.payload).landmark_id] = rejection.reason
                except Exception:  # noqa: BLE001, S112
                    continue
            for landmark_id, view in truth:
                det = found.get(landmark_id)
                err = None if det is None else np.linalg.norm(det.corners_px - view.corners_px,
                                                              axis=1)
                within = None if det is None else np.mean(  # each coordinate, its own sigma
                    np.abs(det.corners_px - view.corners_px) <= 2.0 * det.sigma_px)
                rows.append((view.px_per_module, view.view_angle_deg, err,
                             None if det is None else det.sigma_px, within))
                if det is None and view.px_per_module >= 3.0 and view.view_angle_deg < 60:
                    reason = rejected.get(landmark_id, "not decoded")
                    why[reason] = why.get(reason, 0) + 1
    print(f"accuracy: {len(rows)} rendered codes (detector 'auto', calibration given, seeds "
          f"{11 + seed_offset}-{13 + seed_offset}); corner error = distance to the renderer's"
          " truth, all four corners")
    print("| px/module | views | recall | median px | p95 px | max px | BR median"
          " | median sigma_px | within 2 sigma |")
    print("|---|---|---|---|---|---|---|---|---|")
    bins = [(1.8, 2.5), (2.5, 3.0), (3.0, 4.0), (4.0, 6.0), (6.0, 9.0), (3.0, 9.0)]
    for lo, hi in bins:
        sel = [r for r in rows if lo <= r[0] < hi]
        _print_bin(f"{lo:g}-{hi:g}", sel)
    print("| angle (>= 3 px/module) | views | recall | median px | p95 px | max px | BR median"
          " | median sigma_px | within 2 sigma |")
    print("|---|---|---|---|---|---|---|---|---|")
    for lo, hi in ((0, 20), (20, 40), (40, 50), (50, 60), (60, 70), (0, 60)):
        sel = [r for r in rows if lo <= r[1] < hi and r[0] >= 3.0]
        _print_bin(f"{lo}-{hi} deg", sel)
    print("missed at >= 3 px/module and <= 60 deg: "
          + (", ".join(f"{n} {reason}" for reason, n in sorted(why.items())) or "none"))


def _bench_stages(size: str) -> None:
    """CPU per frame of each stage and per code of the corner chain, in this process.

    On the speed bench's 20 distinct renders (``time.process_time``, medians of 5).
    """
    import cv2  # noqa: PLC0415

    from qrgraph.detection import corners, frame  # noqa: PLC0415
    from qrgraph.detection.decoders import decode  # noqa: PLC0415

    cal, rendered = _render_frames(size, 20, seed=1)
    jpegs = [np.frombuffer(jpeg, np.uint8) for jpeg, _ in rendered]
    images = [cv2.imdecode(j, cv2.IMREAD_GRAYSCALE) for j in jpegs]
    codes = [(im, c) for im in images for c in frame._decoded(im, "auto")[0]]  # noqa: SLF001
    for image in images:  # load the compiled kernels
        frame.detect_frame(image, stamp_ns=0, camera="c", calibration=cal)
    quads = [(im, frame._ordered(im, c)) for im, c in codes]  # noqa: SLF001
    ordered = [(im, q) for im, q in quads if isinstance(q, corners.OrderedQuad)]
    first = [(im, q, corners.refine_corners(im, corners.finder_only(q), cal, search_modules=1.0))
             for im, q in ordered]
    again = [(im, corners.resampled(im, q, r.corners_px)) for im, q, r in first if r is not None]

    def cpu_ms(work, count: int) -> float:  # noqa: ANN001
        times = []
        for _ in range(5):
            start = time.process_time()
            work()
            times.append(time.process_time() - start)
        return 1000 * statistics.median(times) / count

    n, k = len(images), len(codes)
    print(f"stages {size}: CPU ms, {n} distinct renders, {k} codes ({k / n:.2f} per frame)")
    for label, work, count in (
        ("JPEG decode (cv2.imdecode, grey), per frame",
         lambda: [cv2.imdecode(j, cv2.IMREAD_GRAYSCALE) for j in jpegs], n),
        ("zxing-cpp (auto), per frame", lambda: [decode(im, "auto") for im in images], n),
        ("detect_frame, per frame",
         lambda: [frame.detect_frame(im, stamp_ns=0, camera="c", calibration=cal)
                  for im in images], n),
        ("order + two passes + checks, per code",
         lambda: [frame._measure(im, c, cal) for im, c in codes], k),  # noqa: SLF001
        ("  outline checks and ordering",
         lambda: [frame._ordered(im, c) for im, c in codes], k),  # noqa: SLF001
        ("  first pass", lambda: [corners.refine_corners(
            im, corners.finder_only(q), cal, search_modules=1.0) for im, q in ordered],
         len(ordered)),
        ("  resampling the grid",
         lambda: [corners.resampled(im, q, r.corners_px) for im, q, r in first if r is not None],
         len(again)),
        ("  second pass",
         lambda: [corners.refine_corners(im, q, cal, search_modules=0.5) for im, q in again],
         len(again)),
    ):
        print(f"  {label:>45}: {cpu_ms(work, count):.3f}")


def _jpeg_decoders():  # noqa: ANN202
    """Name -> function from JPEG bytes to a grey (H, W) uint8 image, for each one installed."""
    import importlib.util  # noqa: PLC0415
    import io  # noqa: PLC0415

    import cv2  # noqa: PLC0415

    decoders = {"cv2.imdecode (IMREAD_GRAYSCALE)": lambda data: cv2.imdecode(
        np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)}
    if importlib.util.find_spec("turbojpeg") is not None:
        import turbojpeg  # noqa: PLC0415

        tj = turbojpeg.TurboJPEG()
        decoders["PyTurboJPEG (TJPF_GRAY)"] = lambda data: tj.decode(
            data, pixel_format=turbojpeg.TJPF_GRAY)[:, :, 0]
    if importlib.util.find_spec("simplejpeg") is not None:
        import simplejpeg  # noqa: PLC0415

        decoders["simplejpeg (GRAY)"] = lambda data: simplejpeg.decode_jpeg(
            data, colorspace="GRAY")[:, :, 0]
    if importlib.util.find_spec("PIL") is not None:
        from PIL import Image  # noqa: PLC0415

        def pillow(data: bytes) -> np.ndarray:
            image = Image.open(io.BytesIO(data))
            image.draft("L", image.size)  # libjpeg's grey output, as OpenCV asks for
            return np.asarray(image.convert("L"))

        decoders["Pillow (draft L)"] = pillow
    return decoders


def _bench_jpeg(frames: int, repeats: int) -> None:
    """Milliseconds per frame of each installed JPEG decoder to grey; are its pixels cv2's."""
    import importlib.util  # noqa: PLC0415

    import cv2  # noqa: PLC0415

    decoders = _jpeg_decoders()
    print(f"jpeg: {frames} rendered frames per set (quality 85), grey output; median of"
          f" {repeats}; 'same pixels': identical to cv2.imdecode on every frame")
    print("| frames | decoder | ms per frame | same pixels |")
    print("|---|---|---|---|")
    for size in _SIZES:
        _, rendered = _render_frames(size, frames, seed=5)
        grey = [bytes(j) for j, _ in rendered]
        colour = []
        for data in grey:  # a colour JPEG of the same scene (chroma subsampled, as cameras do)
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
            bgr = cv2.merge([image, np.clip(image * 0.9, 0, 255).astype(np.uint8), image])
            colour.append(bytes(cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 85])[1]))
        for label, jpegs in ((f"{size} grey", grey), (f"{size} colour", colour)):
            reference = [decoders["cv2.imdecode (IMREAD_GRAYSCALE)"](j) for j in jpegs]
            for name, decode_jpeg in decoders.items():
                times = []
                for _ in range(repeats):
                    start = time.perf_counter()
                    out = [decode_jpeg(j) for j in jpegs]
                    times.append(time.perf_counter() - start)
                same = all(np.array_equal(a, b) for a, b in zip(out, reference, strict=True))
                worst = max(int(np.abs(a.astype(int) - b).max()) if a.shape == b.shape else -1
                            for a, b in zip(out, reference, strict=True))
                print(f"| {label} | {name} | {1000 * statistics.median(times) / len(jpegs):.2f}"
                      f" | {'yes' if same else f'no (max diff {worst})'} |")
    missing = [name for name, module in (("PyTurboJPEG", "turbojpeg"), ("simplejpeg", "simplejpeg"))
               if importlib.util.find_spec(module) is None]
    if missing:
        print(f"not installed: {', '.join(missing)}")


def _print_bin(label: str, sel: list) -> None:
    found = [r for r in sel if r[2] is not None]
    if not found:
        print(f"| {label} | {len(sel)} | 0 | - | - | - | - | - | - |")
        return
    errs = np.concatenate([r[2] for r in found])
    br = np.array([r[2][2] for r in found])
    print(f"| {label} | {len(sel)} | {100 * len(found) / len(sel):.1f}% | "
          f"{np.median(errs):.3f} | {np.percentile(errs, 95):.3f} | {errs.max():.2f} | "
          f"{np.median(br):.3f} | {np.median([r[3] for r in found]):.3f} | "
          f"{100 * np.mean([r[4] for r in found]):.1f}% |")


def _bench_photos() -> None:
    import cv2  # noqa: PLC0415

    from qrgraph.detection.decoders import decode  # noqa: PLC0415
    from qrgraph.detection.frame import detect_frame  # noqa: PLC0415

    photos = Path(__file__).parents[1] / "tests" / "data" / "qr_photos"
    print("photos: images whose expected payload was decoded exactly / images "
          "(wrong payloads in brackets)")
    print("| folder | images | zxing | zbar | opencv | auto | detector auto (detections) |")
    print("|---|---|---|---|---|---|---|")
    for folder in sorted(p for p in photos.iterdir() if p.is_dir()):
        paths = sorted(folder.glob("*.png"))
        cells = []
        for decoder in ("zxing", "zbar", "opencv", "auto", "detector"):
            hits = wrong = 0
            for path in paths:
                gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
                if decoder == "detector":
                    payloads = [d.payload for d in
                                detect_frame(gray, stamp_ns=0, camera="c").detections]
                else:
                    payloads = [c.payload for c in decode(gray, decoder)]  # type: ignore[arg-type]
                expected = path.with_suffix(".txt")
                if not expected.exists():  # several codes, no expected text: count codes
                    hits += len(payloads)
                    continue
                want = expected.read_bytes()
                hits += want in payloads
                wrong += sum(p != want for p in payloads)
            cells.append(f"{hits} ({wrong})")
        print(f"| {folder.name} | {len(paths)} | " + " | ".join(cells) + " |")


def _case_solve(frames: int, landmarks: int) -> dict[str, float]:
    """Synthetic session (2-3 codes per frame, odometry): the whole ``solve()`` call.

    ``solve()`` initializes, builds, runs LM (with its outlier check and re-solve) and computes
    the landmark marginals; its own per-stage timings are reported. Peak RSS is taken before
    the graph is built once more, only to count its factors.
    """
    from qrgraph.graph.build import build_graph  # noqa: PLC0415
    from qrgraph.graph.init import Initial  # noqa: PLC0415
    from qrgraph.graph.solve import solve  # noqa: PLC0415
    from tests.synthetic import synthetic_session  # noqa: PLC0415

    start = time.perf_counter()
    known = tuple(range(0, landmarks, landmarks // 4))
    problem, truth = synthetic_session(
        frames, seed=0, n_landmarks=landmarks, known_pose_ids=known
    )
    made = time.perf_counter()
    solution = solve(problem)
    solved = time.perf_counter()
    peak = _peak_rss_mib()
    t = solution.timings_s
    errors = solution.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3]
    at_solution = Initial(
        T_map_base=solution.T_map_base,
        T_map_landmark=solution.T_map_landmark,
        size_m=solution.size_m,
    )
    return {
        "frames": frames,
        "detections": len(problem.detections),
        "factors": int(build_graph(problem, at_solution).graph.size()),
        "simulate_s": made - start,
        "solve_total_s": solved - made,
        "initialize_s": t["initialize_s"],
        "build_s": t["build_s"],
        "lm_s": t["solve_s"],
        "iterations": solution.iterations,
        "s_per_iteration": t["solve_s"] / max(solution.iterations, 1),
        "marginals_s": t["marginals_s"],
        "ate_m": float(np.sqrt(np.mean(np.sum(errors**2, axis=1)))),
        "peak_rss_mib": peak,
    }


TAGSLAM = Path(__file__).parents[1] / "tests" / "data" / "tagslam"


def _case_motion(session: str, prior: str) -> dict[str, float]:
    """The solver's stage timings with the motion prior ``on`` or ``off``.

    ``session`` is ``ring:FRAMES`` (``solve()`` of the ring without odometry) or a TagSLAM
    session (``refine`` with its map).
    """
    from qrgraph.graph.motion import MotionPrior  # noqa: PLC0415

    motion = MotionPrior() if prior == "on" else None
    if session.startswith("ring:"):
        from dataclasses import replace  # noqa: PLC0415

        from qrgraph.graph.solve import solve  # noqa: PLC0415
        from tests.synthetic import synthetic_session  # noqa: PLC0415

        problem, truth = synthetic_session(
            int(session[5:]), seed=0, n_landmarks=20, known_pose_ids=(0, 5, 10, 15), odometry=False
        )
        start = time.perf_counter()
        solution = solve(replace(problem, motion_prior=motion))
        total = time.perf_counter() - start
        t, iterations = solution.timings_s, solution.iterations
        errors = solution.T_map_base[:, :3, 3] - truth.T_map_base[:, :3, 3]
        extra = {"ate_m": float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))}
    else:
        from qrgraph.api.records import RefineOptions  # noqa: PLC0415
        from qrgraph.api.refine import refine  # noqa: PLC0415

        options = RefineOptions(
            motion_prior=motion, motion_prior_mode="off" if motion is None else "on"
        )
        result = refine(
            TAGSLAM / session / "session.mcap", map=TAGSLAM / session / "map.json", options=options
        )
        t, iterations = result.summary.timings_s, result.summary.iterations
        total = t["graph_s"]
        extra = {"frames": result.problem.n_frames}
    return {
        "solve_total_s": total,
        "initialize_s": t["initialize_s"],
        "build_s": t["build_s"],
        "lm_s": t["solve_s"],
        "iterations": iterations,
        "s_per_iteration": t["solve_s"] / max(iterations, 1),
        "marginals_s": t["marginals_s"],
        **extra,
    }


def _bench_motion(args: argparse.Namespace) -> None:
    sessions = [f"ring:{args.frames}", "test_1", "test_16", "test_17"]
    rows: dict[tuple[str, str], list[dict[str, float]]] = {}
    for _ in range(args.repeats):
        for session in sessions:
            for prior in ("off", "on"):
                rows.setdefault((session, prior), []).append(
                    _run_case(["motion", session, prior])
                )
    print(f"motion: the motion prior off and on, median of {args.repeats} interleaved runs")
    for session in sessions:
        off, on = (_median_table(rows[session, prior]) for prior in ("off", "on"))
        for prior, row in (("off", off), ("on", on)):
            print(f"  {session} {prior}: " + "  ".join(f"{k} {v:.4g}" for k, v in row.items()))
        print(
            f"  {session} on/off: solve() {on['solve_total_s'] / off['solve_total_s']:.2f},"
            f" LM {on['lm_s'] / off['lm_s']:.2f},"
            f" per iteration {on['s_per_iteration'] / off['s_per_iteration']:.2f}"
        )


def _run_case(args: list[str]) -> dict[str, float]:
    out = subprocess.run(  # noqa: S603 (runs this script itself)
        [sys.executable, __file__, "_case", *args], capture_output=True, text=True, check=True
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def _median_table(rows: list[dict[str, float]]) -> dict[str, float]:
    return {key: statistics.median(row[key] for row in rows) for key in rows[0]}


def _bench_detect(args: argparse.Namespace) -> None:
    if args.what == "decoders":
        _bench_decoders(args.frames)
        return
    if args.what == "accuracy":
        _bench_accuracy(args.frames, args.seed_offset)
        return
    if args.what == "photos":
        _bench_photos()
        return
    if args.what == "jpeg":
        _bench_jpeg(args.frames, args.repeats)
        return
    if args.what == "stages":
        for size in _SIZES:
            _bench_stages(size)
        return
    with tempfile.TemporaryDirectory() as tmp:
        for size in _SIZES:
            path, long_path = Path(tmp) / f"{size}.mcap", Path(tmp) / f"{size}-long.mcap"
            _write_detect_sessions(size, {path: args.frames, long_path: args.long_frames})
            rows = [_run_case(["detect", str(path), args.decoder, str(long_path)])
                    for _ in range(args.repeats)]
            print(f"detect {size}: {args.frames} JPEG frames (20 distinct renders, 2-4 codes"
                  f" each), decoder {args.decoder!r}, 1 process unless named; long_*: a"
                  f" session of {args.long_frames} such frames; median of {args.repeats}")
            for key, value in _median_table(rows).items():
                print(f"  {key:>26}: {value:.4g}")


def _add_detect_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    det = sub.add_parser("detect", help="detection speed per stage, decoders, accuracy, photos")
    det.add_argument("--what", choices=["speed", "decoders", "accuracy", "photos", "stages",
                                        "jpeg"],
                     default="speed")
    det.add_argument("--frames", type=int, default=200)
    det.add_argument("--repeats", type=int, default=3)
    det.add_argument("--decoder", default="auto")
    det.add_argument("--long-frames", type=int, default=1000,
                     help="frames of the long session for the end-to-end runs")
    det.add_argument("--seed-offset", type=int, default=0,
                     help="--what accuracy: add this to the render seeds (another sample)")


def _write_long_session(out: Path, frames: int, rate_hz: float) -> tuple[Path, Path, int]:
    """The ``solve`` ring as a recording of AprilTag detections and odometry, and its map.

    Returns the recording, the map (4 fixed landmark poses, every size) and the detections.
    """
    from qrgraph.geometry import matrix_to_quat_xyzw  # noqa: PLC0415
    from qrgraph.io.mapfile import write_map  # noqa: PLC0415
    from qrgraph.io.writer import RecordingWriter  # noqa: PLC0415
    from qrgraph.types import LandmarkMap, MapLandmark  # noqa: PLC0415
    from tests.synthetic import synthetic_session  # noqa: PLC0415

    landmarks = 20
    known = tuple(range(0, landmarks, landmarks // 4))
    problem, truth = synthetic_session(
        frames, seed=0, n_landmarks=landmarks, known_pose_ids=known, unknown_size_every=0
    )
    camera = problem.cameras["camera"]
    period_ns = round(1e9 / rate_hz)
    t0 = int(problem.frame_stamps_ns[0])
    stamp = {int(s): t0 + i * period_ns for i, s in enumerate(problem.frame_stamps_ns.tolist())}
    by_frame: list[list] = [[] for _ in range(problem.n_frames)]
    for det, i in zip(problem.detections, problem.det_frame.tolist(), strict=True):
        by_frame[i].append(det)
    path = out / "long.mcap"
    frame_id = camera.calibration.frame_id
    assert problem.T_odom_base is not None
    with RecordingWriter(path, force=True) as writer:
        writer.write_tf(t0, [("base_link", frame_id, camera.T_base_cam)], static=True)
        for i in range(problem.n_frames):
            s = stamp[int(problem.frame_stamps_ns[i])]
            if i % round(rate_hz) == 0:
                writer.write_camera_info("/cam0/camera_info", s, camera.calibration)
            writer.write_odometry("/odom", s, "odom", "base_link", problem.T_odom_base[i])
            writer.write_apriltag_detections("/cam0/tags", s, frame_id, by_frame[i])
    entries = [
        MapLandmark(
            landmark_id=lid,
            family="apriltag",
            size_m=float(truth.size_m[j]),
            position_m=truth.T_map_landmark[j][:3, 3].copy() if j in known else None,
            orientation_xyzw=matrix_to_quat_xyzw(truth.T_map_landmark[j][:3, :3])
            if j in known
            else None,
        )
        for j, lid in enumerate(truth.landmark_ids)
    ]
    map_path = out / "map.json"
    write_map(map_path, LandmarkMap(landmarks=tuple(entries)))
    return path, map_path, len(problem.detections)


_CLI = "import sys; from qrgraph.cli import main; sys.exit(main())"


def _bench_scale(args: argparse.Namespace) -> None:
    """``qrgraph refine`` on long sessions, each in its own subprocess: time and peak RSS."""
    print(f"scale: {args.rate_hz:g} Hz AprilTag detections of a ring of 20 codes (2-3 per"
          " frame) + odometry, qrgraph refine --map in a subprocess, one run per size")
    for frames in args.frames:
        with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
            started = time.perf_counter()
            path, map_path, detections = _write_long_session(Path(tmp), frames, args.rate_hz)
            written_s = time.perf_counter() - started
            cmd = [sys.executable, "-c", _CLI, "refine", str(path), "--out", str(Path(tmp) / "out"),
                   "--map", str(map_path)]
            started = time.perf_counter()
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,  # noqa: S603
                                    text=True)
            _, _, code, usage = _wait4(proc)
            wall_s = time.perf_counter() - started
            stderr = proc.stderr.read() if proc.stderr else ""
            row: dict[str, object] = {
                "frames": frames, "hours": round(frames / args.rate_hz / 3600, 3),
                "detections": detections, "file_mib": round(path.stat().st_size / 2**20, 1),
                "write_session_s": round(written_s, 1), "exit": code,
                "refine_wall_s": round(wall_s, 1),
                "refine_cpu_s": round(usage.ru_utime + usage.ru_stime, 1),
                "peak_rss_mib": round(usage.ru_maxrss / 1024.0),
            }
            if code == 0:
                summary = json.loads((Path(tmp) / "out" / "summary.json").read_text())
                row |= {k: round(v, 1) for k, v in summary["timings_s"].items()}
                row["iterations"] = summary["solver"]["iterations"]
            else:
                row["stderr"] = stderr.strip().splitlines()[-3:]
            print("  " + json.dumps(row), flush=True)


def _wait4(proc: subprocess.Popen[str]) -> tuple[int, int, int, resource.struct_rusage]:
    """Wait for ``proc`` and return ``os.wait4``'s pid, status, exit code and its own usage."""
    import os  # noqa: PLC0415

    assert proc.stdout is not None
    proc.stdout.read()  # drain, so that a chatty child never blocks on a full pipe
    pid, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return pid, status, proc.returncode, usage


def _add_scale(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    scale = sub.add_parser("scale", help="qrgraph refine on long sessions: time, peak RSS")
    scale.add_argument("--frames", type=int, nargs="+", default=[27000, 216000])
    scale.add_argument("--rate-hz", type=float, default=30.0)
    scale.add_argument("--tmp", type=Path, help="folder for the sessions (default: system)")


def main() -> None:
    """Parse arguments and run one benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="bench", required=True)
    read = sub.add_parser("read", help="stream and decode a synthetic recording")
    read.add_argument("--frames", type=int, default=3000)
    read.add_argument("--repeats", type=int, default=3)
    read.add_argument("--storage", nargs="+", choices=["mcap", "sqlite3"], default=["mcap"])
    sim = sub.add_parser("simulate", help="render the demo scenario")
    sim.add_argument("--frames", type=int, default=30)
    sim.add_argument("--repeats", type=int, default=3)
    _add_detect_parser(sub)
    solve = sub.add_parser("solve", help="solve() synthetic sessions, per-stage timings")
    solve.add_argument("--frames", type=int, nargs="+", default=[1000, 10000, 50000])
    solve.add_argument("--landmarks", type=int, default=20)
    _add_scale(sub)
    bench_pipeline.add_parser(sub)
    motion = sub.add_parser("motion", help="the cost of the motion prior, off against on")
    for name, default in (("--frames", 2000), ("--repeats", 3)):
        motion.add_argument(name, type=int, default=default)
    case = sub.add_parser("_case")
    case.add_argument("kind")
    case.add_argument("arg")
    case.add_argument("out", nargs="?")
    case.add_argument("extra", nargs="?")
    args = parser.parse_args()

    if args.bench == "_case":
        cases = {
            "read": lambda: _case_read(Path(args.arg)),
            "sqlite3": lambda: _case_sqlite3_copy(Path(args.arg), Path(args.out)),
            "detect": lambda: _case_detect(Path(args.arg), args.out, Path(args.extra)),
            "solve": lambda: _case_solve(int(args.arg), int(args.out)),
            "motion": lambda: _case_motion(args.arg, args.out),
            "simulate": lambda: _case_simulate(int(args.arg), Path(args.out)),
        }
        print(json.dumps(cases[args.kind]()))
        return

    if args.bench in ("read", "detect", "scale", "motion", "pipeline"):
        benches = {"read": _bench_read, "detect": _bench_detect, "scale": _bench_scale,
                   "motion": _bench_motion, "pipeline": bench_pipeline.run}
        benches[args.bench](args)
        return
    if args.bench == "solve":
        print(f"solve: synthetic ring of {args.landmarks} codes, 2-3 per frame, odometry;"
              " one run per size")
        for frames in args.frames:
            row = _run_case(["solve", str(frames), str(args.landmarks)])
            print("  " + "  ".join(f"{key} {value:.4g}" for key, value in row.items()))
        return

    with tempfile.TemporaryDirectory() as tmp:
        rows = [_run_case(["simulate", str(args.frames), str(Path(tmp) / f"s{i}")])
                for i in range(args.repeats)]
        print(f"simulate: demo scenario, {args.frames} frames, median of {args.repeats}")
    for key, value in _median_table(rows).items():
        print(f"  {key:>16}: {value:.4g}")


if __name__ == "__main__":
    main()
