"""Simulate a scenario into a ROS 2 MCAP recording plus ground truth beside it.

``simulate(scenario, out_dir, seed=...)`` writes::

    out_dir/session.mcap          /tf_static, /tf, /odom, /amcl_pose,
                                  /<cam>/image_raw/compressed, /<cam>/camera_info
    out_dir/truth/trajectory.tum  base_link in map at every camera frame's capture time
    out_dir/truth/landmarks.json  true landmark poses and sizes (map schema)
    out_dir/truth/corners.csv     per frame (image stamp) and visible code: the 4 corners' pixels
    out_dir/truth/rig.json        cameras: topics, size, true K and distortion, T_base_cam,
                                  the published (CameraInfo) K and D, image_delay_ns
    out_dir/truth/payloads.json   landmark id -> printed payload text and its format

Every random draw comes from ``numpy.random.SeedSequence(seed)``, one child stream per
purpose, so the same seed gives byte-identical files. Frames are rendered one at a time,
in stamp order with the other messages, and streamed to the writer. A scenario with
``looped_lap`` renders its first lap only and writes those JPEG bytes again for every later
lap (see :class:`~qrgraph.sim.scenarios.Scenario`).
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Final

import numpy as np
from tqdm import tqdm

from qrgraph.errors import OutputError, SimulationError
from qrgraph.geometry import (
    BASE_FRAME,
    MAP_FRAME,
    ODOM_FRAME,
    T_from_xyz_quat_xyzw,
    invert_T,
    matrix_to_quat_xyzw,
)
from qrgraph.io.atomic import atomic_write_text, make_output_dir
from qrgraph.io.mapfile import write_map
from qrgraph.io.tum import write_tum
from qrgraph.io.writer import RecordingWriter, encode_image
from qrgraph.sim.motion import (
    NS_PER_S,
    LocalizationStream,
    OdometryStream,
    PlanarMotion,
    closed_lap,
    repeat_lap,
    sensor_stamps,
    simulate_localization,
    simulate_motion,
    simulate_odometry,
)
from qrgraph.sim.render import (
    CameraRays,
    LabelTexture,
    LabelView,
    Photometry,
    PlacedLabel,
    RoomAppearance,
    build_camera_rays,
    finish_image,
    label_view,
    make_room_appearance,
    qr_label_texture,
    render_background,
    render_labels,
)
from qrgraph.types import LandmarkMap, MapLandmark, Trajectory

if TYPE_CHECKING:
    import numpy.typing as npt

    from qrgraph.sim.scenarios import Scenario
    from qrgraph.sim.scene import CameraSpec, LandmarkSpec
    from qrgraph.types import CameraCalibration

RECORDING_NAME: Final = "session.mcap"
TRUTH_DIR: Final = "truth"
TRUTH_FILES: Final = (
    "trajectory.tum",
    "landmarks.json",
    "corners.csv",
    "rig.json",
    "payloads.json",
)
CORNER_COLUMNS: Final = (
    "stamp_ns",
    "camera",
    "landmark_id",
    "corner",
    "u_px",
    "v_px",
    "px_per_module",
    "view_angle_deg",
    "in_image",
)
ODOM_TOPIC: Final = "/odom"
DECODABLE_PX_PER_MODULE: Final = 3.0
"""Views with all corners in the image and at least this many px per module count as
decodable in :class:`SimResult`."""
_MOTION_BLUR_DEPTH_M: Final = 2.0


@dataclass(frozen=True, slots=True, kw_only=True)
class SimResult:
    """What :func:`simulate` wrote and how it went.

    ``code_views`` counts (frame, code) pairs written to ``corners.csv``;
    ``complete_views`` those with all four corners in the image; ``decodable_views`` those
    also at :data:`DECODABLE_PX_PER_MODULE` px per module or more; ``decodable_frames`` the
    frames with at least one decodable view. ``laps`` is the number of laps of a
    ``looped_lap`` scenario (1 otherwise) and ``rendered_frames`` the frames rendered, the
    first lap's when looped.
    """

    scenario: str
    seed: int
    recording_path: Path
    truth_dir: Path
    duration_s: float
    frame_count: int
    message_count: int
    code_views: int
    complete_views: int
    decodable_views: int
    decodable_frames: int
    render_ms_per_frame: float
    elapsed_s: float
    recording_bytes: int
    laps: int = 1
    rendered_frames: int = 0

    def summary(self) -> str:
        """A few lines for the command line."""
        looped = (
            f"looped lap: {self.rendered_frames} frames rendered, written for each of"
            f" {self.laps} laps\n"
            if self.laps > 1
            else ""
        )
        return looped + (
            f"simulated {self.scenario!r} (seed {self.seed}): {self.duration_s:.1f} s,"
            f" {self.frame_count} frames, {self.message_count} messages,"
            f" {self.recording_bytes / 1e6:.2f} MB -> {self.recording_path}\n"
            f"code views: {self.code_views} ({self.complete_views} complete,"
            f" {self.decodable_views} with >= {DECODABLE_PX_PER_MODULE:g} px/module);"
            f" frames with a decodable code: {self.decodable_frames}/{self.frame_count}\n"
            f"render {self.render_ms_per_frame:.1f} ms/frame, total {self.elapsed_s:.1f} s;"
            f" truth in {self.truth_dir}"
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class _CameraState:
    spec: CameraSpec
    rays: CameraRays
    stamps_ns: npt.NDArray[np.int64]
    gain_phases: tuple[float, float]
    lap_frames: int = 0
    """Frames per lap of a looped session: frame k shows what frame k % lap_frames shows."""


@dataclass(frozen=True, slots=True, kw_only=True)
class _LabelState:
    spec: LandmarkSpec
    texture: LabelTexture
    gain: float
    gradient_x: float
    gradient_y: float
    phase: float


@dataclass(frozen=True, slots=True, kw_only=True)
class _World:
    """Everything fixed for a session: scenario, true motion, sensors, render state."""

    scenario: Scenario
    motion: PlanarMotion
    odometry: OdometryStream
    localization: LocalizationStream | None
    cameras: tuple[_CameraState, ...]
    labels: tuple[_LabelState, ...]
    appearance: RoomAppearance
    laps: int = 1


@dataclass(slots=True)
class _Tally:
    rows: list[tuple[int, str, str, LabelView]]
    frame_count: int = 0
    rendered_frames: int = 0
    decodable_frames: int = 0
    render_s: float = 0.0
    message_count: int = 0


def _check_outputs(out_dir: Path, *, force: bool) -> None:
    paths = [out_dir / RECORDING_NAME, *(out_dir / TRUTH_DIR / name for name in TRUTH_FILES)]
    existing = [str(p.relative_to(out_dir)) for p in paths if p.exists()]
    if existing and not force:
        msg = (
            f"{out_dir} already holds simulator output {existing};"
            " pass force=True (--force) to overwrite it"
        )
        raise OutputError(msg)


def simulate(scenario: Scenario, out_dir: Path, *, seed: int, force: bool = False) -> SimResult:
    """Render ``scenario`` with ``seed`` into ``out_dir`` (see the module docstring).

    Raises :class:`~qrgraph.errors.OutputError` if outputs exist and ``force`` is False.
    """
    started = time.perf_counter()
    if seed < 0:  # numpy's SeedSequence takes none
        msg = f"the seed (--seed) must be a whole number of 0 or more, found {seed}"
        raise SimulationError(msg)
    out_dir = Path(out_dir)
    _check_outputs(out_dir, force=force)
    truth_dir = out_dir / TRUTH_DIR
    make_output_dir(truth_dir)
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(8)]
    world = _build_world(scenario, streams)
    recording_path = out_dir / RECORDING_NAME
    tally = _Tally(rows=[])
    with RecordingWriter(recording_path, force=force) as writer:
        _write_recording(world, writer, tally, streams[4])
        tally.message_count = writer.message_count
    _write_truth(world, truth_dir, tally.rows)
    rows = tally.rows
    return SimResult(
        scenario=scenario.name,
        seed=seed,
        recording_path=recording_path,
        truth_dir=truth_dir,
        duration_s=(
            (world.motion.end_stamp_ns - world.motion.start_stamp_ns) / NS_PER_S
            if scenario.looped_lap
            else scenario.duration_s
        ),
        frame_count=tally.frame_count,
        message_count=tally.message_count,
        code_views=len(rows),
        complete_views=sum(bool(view.in_image.all()) for *_, view in rows),
        decodable_views=sum(_decodable(view) for *_, view in rows),
        decodable_frames=tally.decodable_frames,
        render_ms_per_frame=1000.0 * tally.render_s / max(tally.rendered_frames, 1),
        elapsed_s=time.perf_counter() - started,
        recording_bytes=recording_path.stat().st_size,
        laps=world.laps,
        rendered_frames=tally.rendered_frames,
    )


def _build_world(scenario: Scenario, streams: list[np.random.Generator]) -> _World:
    """Draw the session's motion, sensor streams, timing and lighting from ``streams``."""
    rng_odom, rng_loc, rng_stamps, rng_light, _, rng_room = streams[:6]
    settings = scenario.render
    # stay clear of the motion's ends so that every exposure interval is defined
    margin_ns = round(settings.exposure_s * NS_PER_S) + 1
    laps, lap_ns = 1, 0
    if scenario.looped_lap:
        lap = closed_lap(scenario.path)
        lap_ns = lap.end_stamp_ns
        laps = max(1, round(scenario.duration_s * NS_PER_S / lap_ns))
        motion = repeat_lap(
            lap, start_stamp_ns=scenario.start_stamp_ns, duration_ns=laps * lap_ns + 2 * margin_ns
        )
    else:
        motion = simulate_motion(
            scenario.path, start_stamp_ns=scenario.start_stamp_ns, duration_s=scenario.duration_s
        )
    cameras = tuple(
        _CameraState(
            spec=cam,
            rays=build_camera_rays(cam.calibration, supersampling=settings.supersampling),
            stamps_ns=(
                _lap_stamps(motion.start_stamp_ns + margin_ns, lap_ns, laps, cam, rng_stamps)
                if scenario.looped_lap
                else sensor_stamps(
                    motion.start_stamp_ns + margin_ns,
                    motion.end_stamp_ns - margin_ns,
                    rate_hz=cam.rate_hz,
                    phase_s=cam.phase_s,
                    jitter_s=cam.stamp_jitter_s,
                    rng=rng_stamps,
                )
            ),
            gain_phases=(
                float(rng_light.uniform(0, 2 * math.pi)),
                float(rng_light.uniform(0, 2 * math.pi)),
            ),
        )
        for cam in scenario.rig
    )
    if scenario.looped_lap:
        cameras = tuple(replace(c, lap_frames=len(c.stamps_ns) // laps) for c in cameras)
    labels = tuple(
        _LabelState(
            spec=lm,
            texture=qr_label_texture(
                lm.payload,
                lm.size_m,
                quiet_zone_modules=lm.quiet_zone_modules,
                margin_modules=lm.margin_modules,
            ),
            gain=float(1.0 + rng_light.uniform(-1, 1) * settings.label_gain_spread),
            gradient_x=float(rng_light.uniform(-1, 1) * settings.label_gradient),
            gradient_y=float(rng_light.uniform(-1, 1) * settings.label_gradient),
            phase=float(rng_light.uniform(0, 2 * math.pi)),
        )
        for lm in scenario.landmarks
    )
    return _World(
        scenario=scenario,
        motion=motion,
        odometry=simulate_odometry(motion, scenario.odometry, rng_odom),
        localization=(
            simulate_localization(motion, scenario.localization, rng_loc)
            if scenario.localization is not None
            else None
        ),
        cameras=cameras,
        labels=labels,
        appearance=make_room_appearance(scenario.room, rng_room),
        laps=laps,
    )


def _lap_stamps(
    first_ns: int, lap_ns: int, laps: int, cam: CameraSpec, rng: np.random.Generator
) -> npt.NDArray[np.int64]:
    """Stamps (laps * N,) of a camera in a looped session: one lap's, one lap period apart.

    The lap holds a whole number N of frames, so the camera runs at ``N / lap`` (the nearest
    to its rate); the jitter of the first lap repeats in every lap.
    """
    per_lap = max(1, round(lap_ns * cam.rate_hz / NS_PER_S))
    lap = sensor_stamps(
        first_ns,
        first_ns + lap_ns - 1,
        rate_hz=per_lap * NS_PER_S / lap_ns,
        phase_s=cam.phase_s,
        jitter_s=cam.stamp_jitter_s,
        rng=rng,
    )
    offsets = np.arange(laps, dtype=np.int64)[:, None] * lap_ns
    return np.asarray((lap[None, :] + offsets).reshape(-1), dtype=np.int64)


def _events(world: _World) -> list[tuple[int, int, int]]:
    """``(stamp_ns, source, index)`` of every message, in stamp order.

    Source 0 is odometry, 1 localization, 2 + c camera c; a camera's stamp is its image
    stamp, the capture time plus the scenario's ``image_delay_ns``.
    """
    events = [(int(s), 0, k) for k, s in enumerate(world.odometry.trajectory.stamps_ns)]
    if world.localization is not None:
        events.extend((int(s), 1, k) for k, s in enumerate(world.localization.trajectory.stamps_ns))
    delay_ns = world.scenario.image_delay_ns
    for c, cam in enumerate(world.cameras):
        events.extend((int(s) + delay_ns, 2 + c, k) for k, s in enumerate(cam.stamps_ns))
    events.sort()
    return events


def _write_recording(
    world: _World, writer: RecordingWriter, tally: _Tally, rng_noise: np.random.Generator
) -> None:
    """Write /tf_static, then every message in stamp order, rendering frames as they come."""
    scenario = world.scenario
    writer.write_tf(
        scenario.start_stamp_ns,
        [(BASE_FRAME, c.spec.frame_id, c.spec.T_base_cam) for c in world.cameras],
        static=True,
    )
    odom = world.odometry
    # a looped session's first lap: per camera and lap frame, the JPEG bytes and the truth
    first_lap: dict[tuple[int, int], tuple[bytes, list[tuple[str, LabelView]]]] = {}
    total = sum(len(c.stamps_ns) for c in world.cameras)
    with tqdm(total=total, desc=f"simulate {scenario.name}", unit="frame", disable=None) as bar:
        for stamp, source, index in _events(world):
            if source == 0:
                T = _T_of(odom.trajectory, index)
                cov = odom.trajectory.covariances
                writer.write_tf(stamp, [(ODOM_FRAME, BASE_FRAME, T)])
                writer.write_odometry(
                    ODOM_TOPIC,
                    stamp,
                    ODOM_FRAME,
                    BASE_FRAME,
                    T,
                    pose_covariance=None if cov is None else cov[index],
                    twist_linear_xyz=(float(odom.v_m_s[index]), 0.0, 0.0),
                    twist_angular_xyz=(0.0, 0.0, float(odom.omega_rad_s[index])),
                )
            elif source == 1:
                if world.localization is None or scenario.localization is None:
                    continue
                trajectory = world.localization.trajectory
                cov = trajectory.covariances
                writer.write_pose(
                    scenario.localization.topic,
                    stamp,
                    MAP_FRAME,
                    _T_of(trajectory, index),
                    covariance=None if cov is None else cov[index],
                )
            else:
                cam = world.cameras[source - 2]
                key = (source, index % cam.lap_frames if cam.lap_frames else index)
                if key in first_lap:
                    data, views = first_lap[key]
                else:
                    tic = time.perf_counter()
                    image, views = _render_frame(world, cam, int(cam.stamps_ns[index]), rng_noise)
                    data = encode_image(image, jpeg_quality=scenario.render.jpeg_quality)
                    tally.render_s += time.perf_counter() - tic
                    tally.rendered_frames += 1
                    if cam.lap_frames:
                        first_lap[key] = (data, views)
                spec = cam.spec
                writer.write_compressed_data(spec.image_topic, stamp, spec.frame_id, data)
                writer.write_camera_info(spec.info_topic, stamp, _published(scenario, spec))
                tally.rows.extend((stamp, spec.name, lid, view) for lid, view in views)
                tally.frame_count += 1
                tally.decodable_frames += any(_decodable(view) for _, view in views)
                bar.update(1)


def _published(scenario: Scenario, spec: CameraSpec) -> CameraCalibration:
    """The CameraInfo a camera publishes: its calibration, with the scenario's error if any."""
    error = scenario.calibration_error
    return spec.calibration if error is None else error.published(spec.calibration)


def _decodable(view: LabelView) -> bool:
    return bool(view.in_image.all()) and view.px_per_module >= DECODABLE_PX_PER_MODULE


def _T_of(trajectory: Trajectory, index: int) -> npt.NDArray[np.float64]:
    return T_from_xyz_quat_xyzw(
        trajectory.positions_xyz[index], trajectory.orientations_quat_xyzw[index]
    )


def _render_frame(
    world: _World, cam_state: _CameraState, stamp_ns: int, rng: np.random.Generator
) -> tuple[npt.NDArray[np.uint8], list[tuple[str, LabelView]]]:
    """Render one image of one camera at ``stamp_ns``; also the truth of the codes in it."""
    scenario, motion = world.scenario, world.motion
    settings = scenario.render
    spec, rays = cam_state.spec, cam_state.rays
    cal = spec.calibration
    T_map_cam = motion.T_map_base(stamp_ns) @ spec.T_base_cam
    T_cam_map = invert_T(T_map_cam)
    t_s = (stamp_ns - scenario.start_stamp_ns) / NS_PER_S
    if settings.background:
        radiance = render_background(rays, world.appearance, T_map_cam)
    else:
        radiance = np.full((cal.height_px, cal.width_px), 0.45, dtype=np.float32)
    cos_max = math.cos(math.radians(settings.max_view_angle_deg))
    placed: list[PlacedLabel] = []
    views: list[tuple[str, LabelView]] = []
    for state in world.labels:
        lm = state.spec
        T_cam_landmark = T_cam_map @ lm.T_map_landmark
        t = T_cam_landmark[:3, 3]
        cos_view = float(T_cam_landmark[:3, 2] @ (-t)) / max(float(np.linalg.norm(t)), 1e-12)
        if cos_view <= cos_max:
            continue
        wobble = 1.0 + 0.3 * math.sin(2 * math.pi * t_s / 9.0 + state.phase)
        placed.append(
            PlacedLabel(
                T_cam_landmark=T_cam_landmark,
                texture=state.texture,
                gain=state.gain,
                gradient_x=state.gradient_x * wobble,
                gradient_y=state.gradient_y * wobble,
            )
        )
        view = label_view(
            cal, T_cam_landmark, lm.size_m, state.texture.modules, r_limit=rays.fov_limit
        )
        if view is not None and bool(view.in_image.any()):
            views.append((lm.landmark_id, view))
    render_labels(rays, radiance, placed)
    p1, p2 = cam_state.gain_phases
    flicker = 0.7 * math.sin(2 * math.pi * t_s / 7.0 + p1) + 0.3 * math.sin(
        2 * math.pi * t_s / 2.3 + p2
    )
    photometry = Photometry(
        gain=settings.gain * (1.0 + settings.gain_variation * flicker),
        offset=settings.offset * (1.0 + 0.5 * math.sin(2 * math.pi * t_s / 5.0 + p2)),
        vignetting=settings.vignetting,
        defocus_sigma_px=settings.defocus_sigma_px,
        motion_blur_px=_motion_blur(motion, spec, stamp_ns, settings.exposure_s),
        read_noise_dn=settings.read_noise_dn,
        shot_noise_dn=settings.shot_noise_dn,
    )
    return finish_image(rays, radiance, photometry, rng), views


def _motion_blur(
    motion: PlanarMotion, spec: CameraSpec, stamp_ns: int, exposure_s: float
) -> tuple[float, float]:
    """Image motion (du, dv) px during the exposure of the point 2 m ahead on the axis."""
    if exposure_s <= 0:
        return 0.0, 0.0
    half_ns = round(0.5 * exposure_s * NS_PER_S)
    T_map_cam0 = motion.T_map_base(stamp_ns - half_ns) @ spec.T_base_cam
    T_map_cam1 = motion.T_map_base(stamp_ns + half_ns) @ spec.T_base_cam
    T_map_cam = motion.T_map_base(stamp_ns) @ spec.T_base_cam
    p_map = T_map_cam[:3, :3] @ np.array([0.0, 0.0, _MOTION_BLUR_DEPTH_M]) + T_map_cam[:3, 3]
    K = spec.calibration.K
    uv = []
    for T in (T_map_cam0, T_map_cam1):
        p_cam = invert_T(T)[:3, :3] @ p_map + invert_T(T)[:3, 3]
        uv.append(K[:2, :2] @ (p_cam[:2] / p_cam[2]) + K[:2, 2])
    du, dv = uv[1] - uv[0]
    return float(du), float(dv)


# --------------------------------------------------------------------------------------------
# Truth files


def _write_truth(
    world: _World, truth_dir: Path, rows: list[tuple[int, str, str, LabelView]]
) -> None:
    scenario = world.scenario
    stamps = np.unique(np.concatenate([c.stamps_ns for c in world.cameras]))
    write_tum(truth_dir / "trajectory.tum", world.motion.trajectory(stamps))
    write_map(
        truth_dir / "landmarks.json",
        LandmarkMap(
            frame_id=MAP_FRAME,
            landmarks=tuple(
                MapLandmark(
                    landmark_id=lm.landmark_id,
                    family="qr",
                    size_m=lm.size_m,
                    position_m=lm.position_m,
                    orientation_xyzw=matrix_to_quat_xyzw(lm.T_map_landmark[:3, :3]),
                )
                for lm in scenario.landmarks
            ),
        ),
    )
    atomic_write_text(truth_dir / "corners.csv", _corners_csv(rows))
    atomic_write_text(truth_dir / "rig.json", json.dumps(_rig_document(scenario), indent=1) + "\n")
    payloads = {
        lm.landmark_id: {"payload": lm.payload, "format": lm.payload_format}
        for lm in scenario.landmarks
    }
    atomic_write_text(
        truth_dir / "payloads.json", json.dumps(payloads, indent=1, ensure_ascii=False) + "\n"
    )


def _corners_csv(rows: list[tuple[int, str, str, LabelView]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CORNER_COLUMNS)
    for stamp, camera, landmark_id, view in sorted(rows, key=lambda r: (r[0], r[1], r[2])):
        for k in range(4):
            u, v = view.corners_px[k]
            writer.writerow(
                [
                    stamp,
                    camera,
                    landmark_id,
                    k,
                    f"{u:.6f}",
                    f"{v:.6f}",
                    f"{view.px_per_module:.4f}",
                    f"{view.view_angle_deg:.4f}",
                    int(view.in_image[k]),
                ]
            )
    return buffer.getvalue()


def _rig_document(scenario: Scenario) -> dict[str, object]:
    cameras = []
    for cam in scenario.rig:
        cal = cam.calibration
        published = _published(scenario, cam)
        cameras.append(
            {
                "name": cam.name,
                "frame_id": cam.frame_id,
                "image_topic": cam.image_topic,
                "info_topic": cam.info_topic,
                "rate_hz": cam.rate_hz,
                "width_px": cal.width_px,
                "height_px": cal.height_px,
                "K": [[float(v) for v in row] for row in cal.K],
                "distortion_model": cal.distortion_model,
                "D": [float(v) for v in cal.D],
                "T_base_cam": {
                    "position_m": [float(v) for v in cam.T_base_cam[:3, 3]],
                    "orientation_xyzw": [
                        float(v) for v in matrix_to_quat_xyzw(cam.T_base_cam[:3, :3])
                    ],
                },
                "published_K": [[float(v) for v in row] for row in published.K],
                "published_D": [float(v) for v in published.D],
                "image_delay_ns": scenario.image_delay_ns,
            }
        )
    document: dict[str, object] = {
        "base_frame": BASE_FRAME,
        "cameras": cameras,
        "odometry": {
            "topic": ODOM_TOPIC,
            "frame_id": ODOM_FRAME,
            "child_frame_id": BASE_FRAME,
            "rate_hz": scenario.odometry.rate_hz,
        },
    }
    if scenario.localization is not None:
        document["localization"] = {
            "topic": scenario.localization.topic,
            "frame_id": MAP_FRAME,
            "child_frame_id": BASE_FRAME,
            "rate_hz": scenario.localization.rate_hz,
        }
    return document
