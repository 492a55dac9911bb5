"""Opening recordings: rosbag2's own bags, split and truncated files, and every MCAP layout."""

from __future__ import annotations

import shutil
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from qrgraph.errors import RecordingError
from qrgraph.io import mcap_scan, storage_mcap
from qrgraph.io.recording import open_recording
from qrgraph.io.storage import ros_type_name
from qrgraph.io.writer import RecordingWriter
from qrgraph.types import of_kind

DATA = Path(__file__).parents[1] / "data"
ROSBAG2 = DATA / "rosbag2"
PY_MCAP = ROSBAG2 / "rosbag2_py" / "test" / "resources" / "mcap"
TESTS_MCAP = ROSBAG2 / "rosbag2_tests" / "resources" / "mcap"
MCAP_BAGS = sorted(
    p.parent
    for p in ROSBAG2.rglob("metadata.yaml")
    if yaml.safe_load(p.read_text())["rosbag2_bagfile_information"]["storage_identifier"] == "mcap"
)
ALL_MCAP_FILES = sorted(DATA.rglob("*.mcap"))
TAGSLAM_16 = DATA / "tagslam" / "test_16" / "session.mcap"


def _metadata(folder: Path) -> dict[str, Any]:
    return yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]


# --------------------------------------------------------------------------- rosbag2's bags


def test_the_bags_are_all_found() -> None:
    assert [p.name for p in MCAP_BAGS] == [
        "convert_b",
        "talker",
        "wbag",
        "bag_with_topics_and_service_events",
        "cdr_test",
    ]


@pytest.mark.parametrize("folder", MCAP_BAGS, ids=lambda p: p.name)
def test_counts_match_the_metadata(folder: Path) -> None:
    info = _metadata(folder)
    recording = open_recording(folder)
    assert recording.message_count == info["message_count"]
    for entry in info["topics_with_message_count"]:
        meta = entry["topic_metadata"]
        topic = recording.topics.get(meta["name"])
        count = 0 if topic is None else topic.message_count
        assert count == entry["message_count"], meta["name"]
        if topic is not None:
            assert topic.msg_type == meta["type"]
    assert recording.files == tuple(folder / p for p in info["relative_file_paths"])
    assert not of_kind(recording.findings, "bag_metadata_mismatch")
    if folder.name == "wbag":  # its metadata gives the last file's start and duration
        assert (recording.start_ns, recording.end_ns) == (1000, 2998)
    else:
        assert recording.start_ns == info["starting_time"]["nanoseconds_since_epoch"]
        assert recording.duration_ns == info["duration"]["nanoseconds"]


@pytest.mark.parametrize("path", ALL_MCAP_FILES, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_counts_match_each_files_statistics(path: Path) -> None:
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    assert summary.statistics is not None
    want: dict[str, int] = {}
    for channel_id, count in summary.statistics.channel_message_counts.items():
        topic = summary.channels[channel_id].topic
        want[topic] = want.get(topic, 0) + count
    recording = open_recording(path)
    assert {k: v.message_count for k, v in recording.topics.items() if v.message_count} == {
        k: v for k, v in want.items() if v
    }
    assert recording.message_count == summary.statistics.message_count
    assert recording.start_ns == summary.statistics.message_start_time
    assert recording.end_ns == summary.statistics.message_end_time
    assert sum(1 for _ in recording.raw_messages()) == summary.statistics.message_count


def test_talker_with_version_4_metadata_yields_all_20_messages() -> None:
    # rosbags 0.11.9 reads none of these; the files themselves hold all 20.
    recording = open_recording(PY_MCAP / "talker")
    assert _metadata(PY_MCAP / "talker")["version"] == 4
    messages = list(recording.messages())
    assert len(messages) == 20
    assert {m.topic for m in messages} == {"/topic", "/rosout"}
    hello = [m.message.data for m in messages if m.topic == "/topic"]
    assert len(hello) == 10
    assert all(text.startswith("Hello, world!") for text in hello)
    assert recording.topics["/parameter_events"].message_count == 0
    assert recording.topics["/parameter_events"].first_ns is None
    assert recording.findings == []


def test_split_bag_yields_every_message_of_its_five_files_in_log_time_order() -> None:
    folder = PY_MCAP / "wbag"
    recording = open_recording(folder)
    assert [p.name for p in recording.files] == [f"wbag_{i}.mcap" for i in range(5)]
    per_file = [open_recording(p).message_count for p in recording.files]
    assert per_file == [1246, 1240, 1240, 1240, 1108]
    times = [m.log_time_ns for m in recording.messages()]
    assert len(times) == sum(per_file) == 6074
    assert times == sorted(times)
    assert recording.topics["AAA"].message_count == 804


def test_folder_without_metadata_reads_every_mcap_in_natural_order() -> None:
    folder = PY_MCAP / "reindex_test_bags" / "multiple_files"
    assert not (folder / "metadata.yaml").exists()
    recording = open_recording(folder)
    assert [p.name for p in recording.files] == [f"multiple_files_{i}.mcap" for i in range(3)]
    assert [open_recording(p).message_count for p in recording.files] == [1324, 1324, 529]
    times = [m.log_time_ns for m in recording.messages()]
    assert len(times) == 1324 + 1324 + 529
    assert times == sorted(times)


def test_natural_order_puts_10_after_9(tmp_path: Path) -> None:
    source = PY_MCAP / "reindex_test_bags" / "multiple_files" / "multiple_files_2.mcap"
    for i in (10, 9, 1):
        shutil.copy(source, tmp_path / f"bag_{i}.mcap")
    assert [p.name for p in open_recording(tmp_path).files] == [
        "bag_1.mcap",
        "bag_9.mcap",
        "bag_10.mcap",
    ]


def test_service_event_topics_are_skipped_with_a_warning() -> None:
    recording = open_recording(TESTS_MCAP / "bag_with_topics_and_service_events")
    messages = list(recording.messages())
    assert [m.topic for m in messages] == ["/test_topic1", "/test_topic2"]
    assert [(f.kind, f.severity, f.subject) for f in recording.findings] == [
        ("undecodable_topic", "warning", "/test_service1/_service_event"),
        ("undecodable_topic", "warning", "/test_service2/_service_event"),
    ]
    with pytest.raises(RecordingError, match=r"cannot decode topic '/test_service2/_service_ev"):
        list(recording.messages(["/test_service2/_service_event"]))
    assert len(list(recording.raw_messages(["/test_service2/_service_event"]))) == 4


def test_metadata_yaml_itself_opens_its_folder() -> None:
    recording = open_recording(PY_MCAP / "talker" / "metadata.yaml")
    assert recording.path == PY_MCAP / "talker"
    assert recording.message_count == 20


# --------------------------------------------------------------------------- refusals


def test_missing_path_raises_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"recording .*nope\.mcap does not exist"):
        open_recording(tmp_path / "nope.mcap")


def test_empty_folder_and_non_mcap_file_are_refused(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match=r"holds neither metadata\.yaml nor any \.mcap"):
        open_recording(tmp_path)
    text = tmp_path / "notes.mcap"
    text.write_bytes(b"hello, this is not an MCAP file")
    with pytest.raises(RecordingError, match=r"notes\.mcap is not an MCAP file: it does not start"):
        open_recording(text)


@pytest.mark.parametrize("suffix", [".mcap", ".db3"])
def test_a_file_that_is_not_a_recording_is_refused_without_quoting_its_bytes(
    suffix: str, tmp_path: Path
) -> None:
    # before 2026-12-21 the message quoted the file's first bytes ("it starts with b'...'"),
    # and said "starts with b''" of an empty file
    what = "an MCAP file" if suffix == ".mcap" else "an SQLite database"
    empty = tmp_path / f"empty{suffix}"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match=rf"empty\{suffix} is not {what}: it is empty$"):
        open_recording(empty)
    secret = tmp_path / f"secret{suffix}"
    secret.write_bytes(b"hunter2:$6$TOPSECRET")
    with pytest.raises(RecordingError) as raised:
        open_recording(secret)
    assert f"is not {what}: it does not start with its magic bytes" in str(raised.value)
    assert "hunter2" not in str(raised.value)


@pytest.mark.parametrize("entry", ["ABSOLUTE", "../secret.mcap", "../../secret.mcap", "sub/../.."])
def test_metadata_cannot_make_qrgraph_open_a_file_outside_the_bag(
    entry: str, tmp_path: Path
) -> None:
    # before 2026-12-21 `relative_file_paths: [/etc/shadow]` or `../..` opened that file, and
    # the error quoted its first bytes
    secret = tmp_path / "secret.mcap"
    secret.write_bytes(b"hunter2:$6$TOPSECRET")
    bag = tmp_path / "a" / "talker"
    shutil.copytree(PY_MCAP / "talker", bag)
    entry = str(secret) if entry == "ABSOLUTE" else entry
    meta = bag / "metadata.yaml"
    listed = f"  - talker.mcap\n  - {entry}\n"
    meta.write_text(meta.read_text().replace("  - talker.mcap\n", listed))
    with pytest.raises(RecordingError) as raised:
        open_recording(bag)
    said = str(raised.value)
    assert said.startswith(f"{meta}: relative_file_paths entry {entry!r} is outside the bag folder")
    assert "hunter2" not in said


def test_the_bag_folder_name_in_a_listed_path_is_still_read(tmp_path: Path) -> None:
    # older rosbag2 lists files as FOLDER/FILE; that stays inside the folder
    bag = tmp_path / "talker"
    shutil.copytree(PY_MCAP / "talker", bag)
    meta = bag / "metadata.yaml"
    meta.write_text(meta.read_text().replace("  - talker.mcap\n", "  - talker/talker.mcap\n"))
    assert sum(t.message_count for t in open_recording(bag).topics.values()) == 20


def test_metadata_nested_too_deeply_or_with_a_list_for_a_topic_name_is_one_error(
    tmp_path: Path,
) -> None:
    # before 2026-12-21: a RecursionError, and a TypeError (unhashable list), tracebacks both
    bag = tmp_path / "talker"
    shutil.copytree(PY_MCAP / "talker", bag)
    meta = bag / "metadata.yaml"
    text = meta.read_text()
    meta.write_text("[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(
        RecordingError, match=r"metadata\.yaml: nested too deeply to read; expected a rosbag2"
    ):
        open_recording(bag)
    meta.write_text(text.replace("      name: /topic\n", "      name: [/topic, /other]\n"))
    with pytest.raises(
        RecordingError,
        match=r"metadata\.yaml: topics_with_message_count\[\]\.topic_metadata\.name must be a"
        r" topic name \(a string\), found \['/topic', '/other'\]",
    ):
        open_recording(bag)


def test_metadata_listing_a_missing_file_is_refused(tmp_path: Path) -> None:
    shutil.copytree(PY_MCAP / "talker", tmp_path / "talker")
    (tmp_path / "talker" / "talker.mcap").rename(tmp_path / "talker" / "other.mcap")
    with pytest.raises(
        RecordingError,
        match=r"metadata\.yaml lists 'talker\.mcap', which is not in .*; files present:"
        r" \['metadata\.yaml', 'other\.mcap'\]",
    ):
        open_recording(tmp_path / "talker")


def test_file_compressed_bags_are_refused(tmp_path: Path) -> None:
    shutil.copytree(PY_MCAP / "talker", tmp_path / "talker")
    meta = tmp_path / "talker" / "metadata.yaml"
    meta.write_text(meta.read_text().replace("compression_mode: ''", "compression_mode: FILE"))
    with pytest.raises(RecordingError, match=r"the bag uses rosbag2 file compression"):
        open_recording(tmp_path / "talker")


def test_metadata_that_disagrees_with_the_files_is_reported(tmp_path: Path) -> None:
    shutil.copytree(PY_MCAP / "talker", tmp_path / "talker")
    meta = tmp_path / "talker" / "metadata.yaml"
    meta.write_text(meta.read_text().replace("message_count: 20", "message_count: 21"))
    recording = open_recording(tmp_path / "talker")
    (finding,) = recording.findings
    assert (finding.kind, finding.subject) == ("bag_metadata_mismatch", str(meta))
    assert finding.data == {"stated": 21, "found": 20}


def test_unknown_topic_lists_the_topics_present() -> None:
    recording = open_recording(PY_MCAP / "talker")
    with pytest.raises(
        RecordingError,
        match=r"topic '/chatter' is not in .*talker; topics present: \['/parameter_events',"
        r" '/rosout', '/topic'\]",
    ):
        list(recording.messages(["/chatter"]))


# --------------------------------------------------------------------------- truncation


def _payloads(path: Path) -> list[tuple[str, int, bytes]]:
    return [(m.topic, m.log_time_ns, m.data) for m in open_recording(path).raw_messages()]


def test_truncated_session_keeps_the_complete_messages_before_the_cut(tmp_path: Path) -> None:
    data = TAGSLAM_16.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    original = _payloads(TAGSLAM_16)
    recording = open_recording(cut)
    got = [(m.topic, m.log_time_ns, m.data) for m in recording.raw_messages()]
    assert 0 < len(got) < len(original)
    assert got == original[: len(got)]
    assert recording.message_count == len(got)
    (finding,) = recording.findings
    assert (finding.kind, finding.severity, finding.subject) == (
        "truncated_file",
        "warning",
        str(cut),
    )
    assert finding.data == {
        "damage": "truncated",
        "offset": 44,  # the chunk cut off
        "bytes_unreadable": len(data) // 2 - 44,
    }
    assert f"({len(got)} messages read from it); kept {len(got)} complete" in finding.message
    # The decoded messages are whole.
    decoded = list(recording.messages(["/cam0/camera_info"]))
    assert all(m.message.width == 1280 for m in decoded)


@pytest.mark.parametrize("fraction", [0.001, 0.1, 0.3, 0.7, 0.97, 0.999])
def test_truncated_anywhere_yields_a_prefix_and_a_warning(tmp_path: Path, fraction: float) -> None:
    data = TAGSLAM_16.read_bytes()
    size = max(8, int(len(data) * fraction))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:size])
    original = _payloads(TAGSLAM_16)
    recording = open_recording(cut)
    got = _payloads(cut)
    assert got == original[: len(got)]
    (finding,) = recording.findings
    assert (finding.kind, finding.subject) == ("truncated_file", str(cut))
    offset, unreadable = finding.data["offset"], finding.data["bytes_unreadable"]
    assert isinstance(offset, int)
    assert isinstance(unreadable, int)
    assert offset + unreadable == size  # from the record cut off to the end of the file
    if fraction > 0.95:  # only the summary section is lost
        assert len(got) == len(original)
        assert finding.data["messages_lost"] == 0


def test_file_cut_between_records_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "loose.mcap"
    _write_variant(path, [("/a", 10), ("/a", 20), ("/a", 30)], use_chunking=False)
    data = path.read_bytes()
    # The data section ends with DataEnd (opcode 0x0F, 4-byte body): cut just before it.
    data_end = data.rindex(b"\x0f" + struct.pack("<Q", 4))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:data_end])
    recording = open_recording(cut)
    assert [m.log_time_ns for m in recording.messages()] == [10, 20, 30]
    (finding,) = recording.findings
    assert (finding.kind, finding.subject) == ("truncated_file", str(cut))
    assert finding.data == {"damage": "truncated", "offset": data_end, "bytes_unreadable": 0}


# --------------------------------------------------------------------------- MCAP layouts


def _string_cdr(text: str) -> bytes:
    raw = text.encode() + b"\x00"
    return b"\x00\x01\x00\x00" + struct.pack("<I", len(raw)) + raw


def _write_variant(
    path: Path,
    messages: list[tuple[str, int]],
    *,
    chunk_size: int = 200,
    compression: CompressionType = CompressionType.ZSTD,
    index_types: IndexType = IndexType.ALL,
    use_chunking: bool = True,
    summary: bool = True,
) -> None:
    with path.open("wb") as stream:
        writer = Writer(
            stream,
            chunk_size=chunk_size,
            compression=compression,
            index_types=index_types if summary else IndexType.NONE,
            use_chunking=use_chunking,
            use_statistics=summary,
            use_summary_offsets=summary,
            repeat_channels=summary,
            repeat_schemas=summary,
        )
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data\n")
        channels: dict[str, int] = {}
        for i, (topic, log_time) in enumerate(messages):
            if topic not in channels:
                channels[topic] = writer.register_channel(topic, "cdr", schema)
            data = _string_cdr(f"{topic} {i}")
            writer.add_message(channels[topic], log_time, data, log_time, sequence=i)
        writer.finish()


VARIANTS: dict[str, dict[str, Any]] = {
    "zstd chunks": {},
    "lz4 chunks": {"compression": CompressionType.LZ4},
    "plain chunks": {"compression": CompressionType.NONE},
    "chunks without message indexes": {"index_types": IndexType.CHUNK},
    "loose messages with a summary": {"use_chunking": False},
    "chunks without a summary": {"summary": False},
    "loose messages without a summary": {"use_chunking": False, "summary": False},
}


def _jittered(n: int, seed: int) -> list[tuple[str, int]]:
    rng = np.random.default_rng(seed)
    times = np.arange(n) * 1000 + rng.integers(-3000, 3000, n) + 10_000
    return [(f"/t{int(k)}", int(t)) for k, t in zip(rng.integers(0, 3, n), times, strict=True)]


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_layout_yields_all_messages_in_log_time_order(
    tmp_path: Path, variant: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(mcap_scan, "_LOOSE_SEGMENT_MESSAGES", 16)
    written = _jittered(300, seed=1)
    path = tmp_path / "v.mcap"
    _write_variant(path, written, **VARIANTS[variant])
    recording = open_recording(path)
    assert recording.findings == []
    got = [(m.topic, m.log_time_ns) for m in recording.messages()]
    assert [t for _, t in got] == sorted(t for _, t in written)
    assert sorted(got) == sorted(written)
    for topic, info in recording.topics.items():
        times = [t for name, t in written if name == topic]
        assert info == (topic, "std_msgs/msg/String", len(times), min(times), max(times))
    texts = [m.message.data for m in recording.messages(["/t1"], start_ns=50_000, end_ns=90_000)]
    want = [(i, t) for i, (name, t) in enumerate(written) if name == "/t1" and 50_000 <= t < 90_000]
    assert texts == [f"/t1 {i}" for i, _ in sorted(want, key=lambda it: (it[1], it[0]))]


@settings(max_examples=40, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    times=st.lists(st.integers(0, 10_000), min_size=1, max_size=60),
    chunk_size=st.sampled_from([50, 300, 5000]),
    variant=st.sampled_from(list(VARIANTS)),
)
def test_any_log_times_come_out_sorted(
    tmp_path_factory: pytest.TempPathFactory, times: list[int], chunk_size: int, variant: str
) -> None:
    path = tmp_path_factory.mktemp("fuzz") / "f.mcap"
    options = dict(VARIANTS[variant])
    options.setdefault("chunk_size", chunk_size)
    _write_variant(path, [("/a", t) for t in times], **options)
    got = [m.log_time_ns for m in open_recording(path).raw_messages()]
    assert got == sorted(times)


def test_split_files_with_clashing_schema_ids_decode_each_with_its_own_schema(
    tmp_path: Path,
) -> None:
    folder = tmp_path / "bag"
    folder.mkdir()
    with RecordingWriter(folder / "bag_0.mcap") as w:  # schema id 1: TFMessage
        w.write_tf(100, [("odom", "base_link", np.eye(4))])
    with RecordingWriter(folder / "bag_1.mcap") as w:  # schema id 1: Odometry
        w.write_odometry("/odom", 200, "odom", "base_link", np.eye(4))
    messages = list(open_recording(folder).messages())
    assert [(m.topic, m.msg_type) for m in messages] == [
        ("/tf", "tf2_msgs/msg/TFMessage"),
        ("/odom", "nav_msgs/msg/Odometry"),
    ]
    assert messages[0].message.transforms[0].child_frame_id == "base_link"
    assert messages[1].message.child_frame_id == "base_link"


def test_messages_without_schema_or_cdr_are_skipped_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "mixed.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="test")
        ros = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data\n")
        js = writer.register_schema("Thing", "jsonschema", b"{}")
        a = writer.register_channel("/ros", "cdr", ros)
        b = writer.register_channel("/json", "json", js)
        c = writer.register_channel("/bare", "cdr", 0)
        for i in range(3):
            writer.add_message(a, 10 * i, _string_cdr("x"), 10 * i)
            writer.add_message(b, 10 * i + 1, b"{}", 10 * i + 1)
            writer.add_message(c, 10 * i + 2, b"??", 10 * i + 2)
        writer.finish()
    recording = open_recording(path)
    assert [m.topic for m in recording.messages()] == ["/ros"] * 3
    assert recording.topics["/json"].msg_type == "Thing"
    assert recording.topics["/bare"].msg_type == ""
    assert [(f.kind, f.subject, f.data) for f in recording.findings] == [
        ("undecodable_topic", "/json", {"file": str(path), "messages": 3}),
        ("undecodable_topic", "/bare", {"file": str(path), "messages": 3}),
    ]
    assert recording.findings[0].message.endswith("message encoding is 'json', expected 'cdr'")
    with pytest.raises(RecordingError, match=r"cannot decode topic '/bare': the channel has no"):
        list(recording.messages(["/bare"]))
    assert len(list(recording.raw_messages())) == 9


def test_corrupt_chunk_raises_naming_the_file_and_offset(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    data = bytearray(TAGSLAM_16.read_bytes())
    data[2000:2100] = bytes(100)  # inside the zstd data of the only chunk, at byte 44
    path.write_bytes(bytes(data))
    recording = open_recording(path, strict=True)  # the summary is intact
    with pytest.raises(RecordingError, match=r"bad\.mcap: cannot read the records at byte 44:"):
        list(recording.messages())


def test_corrupt_message_bytes_raise_naming_topic_and_time(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data\n")
        channel = writer.register_channel("/s", "cdr", schema)
        writer.add_message(channel, 7, b"\x00\x01\x00\x00\x05", 7)  # cut-off length
        writer.finish()
    with pytest.raises(
        RecordingError,
        match=r"cannot decode the std_msgs/msg/String message on '/s' logged at 0\.000000007 s",
    ):
        list(open_recording(path, strict=True).messages())


def test_reading_is_lazy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "many.mcap"
    _write_variant(path, [("/a", t) for t in range(0, 2000, 10)], chunk_size=100)
    loaded: list[int] = []
    original = storage_mcap._segment_messages

    def counting(stream: Any, path: Path, segment: Any) -> Any:
        loaded.append(segment.offset)
        return original(stream, path, segment)

    monkeypatch.setattr(storage_mcap, "_segment_messages", counting)
    recording = open_recording(path)
    messages = recording.messages()
    first = next(messages)
    assert first.log_time_ns == 0
    assert len(loaded) == 1  # one chunk read of many
    messages.close()
    assert recording.first_message("/a") is not None
    assert len(loaded) == 2


@pytest.mark.slow
@settings(max_examples=200, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    variant=st.sampled_from(list(VARIANTS)),
    flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), min_size=1, max_size=4),
    keep=st.floats(0.0, 1.0),
)
def test_damaged_bytes_never_crash_the_reader(
    tmp_path_factory: pytest.TempPathFactory,
    variant: str,
    flips: list[tuple[float, int]],
    keep: float,
) -> None:
    folder = tmp_path_factory.mktemp("damaged")
    path = folder / "v.mcap"
    _write_variant(path, _jittered(40, seed=2), chunk_size=300, **VARIANTS[variant])
    data = bytearray(path.read_bytes())
    for where, value in flips:
        data[min(int(where * len(data)), len(data) - 1)] = value
    path.write_bytes(bytes(data[: max(8, int(keep * len(data)))]))
    try:
        recording = open_recording(path)
        for _ in recording.raw_messages():
            pass
        for _ in recording.messages():
            pass
    except RecordingError:
        pass


def test_type_names_gain_their_msg() -> None:
    assert ros_type_name("std_msgs/String") == "std_msgs/msg/String"
    assert ros_type_name("std_msgs/msg/String") == "std_msgs/msg/String"
    assert ros_type_name("Thing") == "Thing"
