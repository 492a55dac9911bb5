"""rosbag2 bags with sqlite3 storage (``.db3``): rosbag2's own bags and Humble-layout copies.

The version-4 bags (with ``message_definitions``) were written by rosbag2 itself, each beside
an MCAP twin of the same recording. Humble bags (schema version 3, no definitions) are written
here from the demo recording by :func:`write_humble_bag`, which follows rosbag2's Humble
``sqlite_storage.cpp`` layout and reads the source with the ``mcap`` library, not with qrgraph.
"""

from __future__ import annotations

import shutil
import sqlite3
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from qrgraph.api.records import OutputOptions
from qrgraph.cli import main
from qrgraph.errors import RecordingError
from qrgraph.io.msgdefs import known_types
from qrgraph.io.recording import Recording, open_recording
from qrgraph.io.tum import read_tum
from tests.helpers import refine_into

ROOT = Path(__file__).parents[2]
ROSBAG2 = ROOT / "tests" / "data" / "rosbag2"
CDR_TEST = ROSBAG2 / "rosbag2_tests" / "resources" / "sqlite3" / "cdr_test"
CDR_TEST_MCAP = ROSBAG2 / "rosbag2_tests" / "resources" / "mcap" / "cdr_test"
TALKER = ROSBAG2 / "rosbag2_py" / "test" / "resources" / "sqlite3" / "talker"
TALKER_MCAP = ROSBAG2 / "rosbag2_py" / "test" / "resources" / "mcap" / "talker"
DEMO = ROOT / "recordings" / "demo" / "session.mcap"

Row = tuple[str, int, bytes]

_HUMBLE_TABLES = """
CREATE TABLE schema(schema_version INTEGER PRIMARY KEY,ros_distro TEXT NOT NULL);
INSERT INTO schema VALUES(3,'humble');
CREATE TABLE metadata(id INTEGER PRIMARY KEY,metadata_version INTEGER NOT NULL,metadata TEXT NOT NULL);
CREATE TABLE topics(id INTEGER PRIMARY KEY,name TEXT NOT NULL,type TEXT NOT NULL,serialization_format TEXT NOT NULL,offered_qos_profiles TEXT NOT NULL);
CREATE TABLE messages(id INTEGER PRIMARY KEY,topic_id INTEGER NOT NULL,timestamp INTEGER NOT NULL, data BLOB NOT NULL);
CREATE INDEX timestamp_idx ON messages (timestamp ASC);
"""  # noqa: E501 - rosbag2's statements as it writes them


def write_humble_bag(
    source: Path,
    folder: Path,
    *,
    files: int = 1,
    file_of: Callable[[int, str], int] | None = None,
    metadata: bool = True,
) -> Path:
    """Write the messages of an MCAP file as a Humble sqlite3 bag; returns ``folder``.

    Messages go in file order to ``folder/bag_K.db3``, K = ``file_of(index, topic)``, by
    default ``files`` consecutive parts, as rosbag2 splits. ``metadata`` writes the version-5
    ``metadata.yaml`` that Humble writes.
    """
    with source.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        rows = [
            (c.id, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)
        ]
    split = file_of or (lambda i, _topic: i * files // len(rows))
    folder.mkdir(parents=True, exist_ok=True)
    parts: dict[int, list[tuple[int, int, bytes]]] = {}
    for i, row in enumerate(rows):
        parts.setdefault(split(i, summary.channels[row[0]].topic), []).append(row)
    names = [f"bag_{k}.db3" for k in sorted(parts)]
    for k, name in zip(sorted(parts), names, strict=True):
        with sqlite3.connect(folder / name) as db:
            db.executescript(_HUMBLE_TABLES)
            for channel in summary.channels.values():
                db.execute(
                    "INSERT INTO topics VALUES (?, ?, ?, ?, ?)",
                    (
                        channel.id,
                        channel.topic,
                        summary.schemas[channel.schema_id].name,
                        channel.message_encoding,
                        channel.metadata.get("offered_qos_profiles", ""),
                    ),
                )
            db.executemany(
                "INSERT INTO messages (topic_id, timestamp, data) VALUES (?, ?, ?)", parts[k]
            )
        db.close()
    if metadata:
        counts = {c.id: sum(1 for r in rows if r[0] == c.id) for c in summary.channels.values()}
        times = [r[1] for r in rows]
        info = {
            "version": 5,
            "storage_identifier": "sqlite3",
            "duration": {"nanoseconds": max(times) - min(times)},
            "starting_time": {"nanoseconds_since_epoch": min(times)},
            "message_count": len(rows),
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": c.topic,
                        "type": summary.schemas[c.schema_id].name,
                        "serialization_format": c.message_encoding,
                        "offered_qos_profiles": c.metadata.get("offered_qos_profiles", ""),
                    },
                    "message_count": counts[c.id],
                }
                for c in summary.channels.values()
            ],
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": names,
        }
        text = yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
        (folder / "metadata.yaml").write_text(text)
    return folder


def _rows(recording: Recording, **options: int) -> list[Row]:
    return [(m.topic, m.log_time_ns, m.data) for m in recording.raw_messages(**options)]


def _state(folder: Path) -> list[tuple[str, int, int]]:
    """Every file below ``folder`` with its size and mtime (ns)."""
    return sorted(
        (str(p.relative_to(folder)), p.stat().st_size, p.stat().st_mtime_ns)
        for p in folder.rglob("*")
    )


@pytest.fixture(scope="module")
def humble(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo recording as a Humble bag split into two files, with its metadata.yaml."""
    return write_humble_bag(DEMO, tmp_path_factory.mktemp("humble") / "demo", files=2)


@pytest.fixture(scope="module")
def demo_rows() -> list[Row]:
    return _rows(open_recording(DEMO))


# --------------------------------------------------------------------------- rosbag2's bags


def test_cdr_test_matches_its_mcap_twin_byte_for_byte() -> None:
    ours, twin = open_recording(CDR_TEST), open_recording(CDR_TEST_MCAP)
    assert ours.topics == twin.topics
    assert {t.msg_type for t in ours.topics.values()} == {
        "test_msgs/msg/BasicTypes",
        "test_msgs/msg/Arrays",
    }
    assert not {t.msg_type for t in ours.topics.values()} & set(known_types())
    assert (ours.message_count, ours.start_ns, ours.end_ns) == (7, twin.start_ns, twin.end_ns)
    assert _rows(ours) == _rows(twin)
    # test_msgs is unknown to qrgraph: these decode with the file's message_definitions.
    decoded = [(m.topic, m.log_time_ns, repr(m.message)) for m in ours.messages()]
    assert decoded == [(m.topic, m.log_time_ns, repr(m.message)) for m in twin.messages()]
    arrays = next(m.message for m in ours.messages(["/array_topic"]))
    assert arrays.bool_values == [True, False, True]
    assert ours.files == (CDR_TEST / "cdr_test_0.db3",)
    assert ours.findings == []
    assert not ours.damage.damaged


def test_talker_matches_its_mcap_twin() -> None:
    ours, twin = open_recording(TALKER), open_recording(TALKER_MCAP)
    assert {k: t.message_count for k, t in ours.topics.items()} == {
        "/rosout": 10,
        "/parameter_events": 0,
        "/topic": 10,
    }
    assert ours.topics == twin.topics
    assert _rows(ours) == _rows(twin)
    hello = [m.message.data for m in ours.messages(["/topic"])]
    assert hello == [m.message.data for m in twin.messages(["/topic"])]
    assert hello == [f"Hello, world! {i}" for i in range(10)]
    assert ours.findings == []


def test_a_bare_db3_file_a_folder_without_metadata_and_the_metadata_itself_open(
    tmp_path: Path,
) -> None:
    db3 = TALKER / "talker.db3"
    shutil.copy(db3, tmp_path / "talker.db3")
    for path in (db3, tmp_path, TALKER / "metadata.yaml"):
        recording = open_recording(path)
        assert recording.message_count == 20
        assert recording.files == ((TALKER if path != tmp_path else tmp_path) / "talker.db3",)


def test_an_empty_definition_for_an_unknown_type_makes_its_topic_undecodable(
    tmp_path: Path,
) -> None:
    path = tmp_path / "talker.db3"
    shutil.copy(TALKER / "talker.db3", path)
    with sqlite3.connect(path) as db:
        db.execute("UPDATE message_definitions SET encoded_message_definition = ''")
    db.close()
    recording = open_recording(path)
    assert [m.topic for m in recording.messages()] == []
    assert [(f.kind, f.subject, f.data) for f in recording.findings] == [
        ("undecodable_topic", "/rosout", {"file": str(path), "messages": 10}),
        ("undecodable_topic", "/topic", {"file": str(path), "messages": 10}),
    ]
    assert recording.findings[1].message.endswith(
        "the file holds no message definition of 'std_msgs/msg/String' and qrgraph knows none"
    )
    with pytest.raises(RecordingError, match=r"cannot decode topic '/topic': the file holds no"):
        list(recording.messages(["/topic"]))
    assert _rows(recording) == _rows(open_recording(TALKER))


def test_a_message_that_does_not_decode_is_skipped_by_its_id(tmp_path: Path) -> None:
    path = tmp_path / "talker.db3"
    shutil.copy(TALKER / "talker.db3", path)
    with sqlite3.connect(path) as db:
        (bad,) = db.execute("SELECT MIN(id) FROM messages WHERE topic_id = 3").fetchone()
        db.execute("UPDATE messages SET data = x'0001000005' WHERE id = ?", (bad,))
    db.close()
    recording = open_recording(path)
    assert len(list(recording.messages(["/topic"]))) == 9
    assert recording.damage.messages_skipped == 1
    assert recording.damage.items[0].message_id == bad
    (finding,) = recording.findings
    assert (finding.kind, finding.severity, finding.subject) == (
        "undecodable_message",
        "warning",
        "/topic",
    )
    assert finding.data["message_id"] == bad
    assert finding.data["file"] == str(path)
    with pytest.raises(RecordingError, match=r"cannot decode the std_msgs/msg/String message on"):
        list(open_recording(path, strict=True).messages(["/topic"]))


# --------------------------------------------------------------------------- Humble bags


def test_a_humble_bag_decodes_every_topic_like_the_mcap(humble: Path) -> None:
    ours, mcap = open_recording(humble), open_recording(DEMO)
    assert [p.name for p in ours.files] == ["bag_0.db3", "bag_1.db3"]
    assert ours.topics == mcap.topics
    assert ours.findings == []
    assert _rows(ours) == _rows(mcap)
    for topic in mcap.topics:
        assert [(m.log_time_ns, repr(m.message)) for m in ours.messages([topic])] == [
            (m.log_time_ns, repr(m.message)) for m in mcap.messages([topic])
        ], topic
    window = {"start_ns": mcap.start_ns + 3_000_000_000, "end_ns": mcap.start_ns + 9_000_000_000}
    assert _rows(ours, **window) == _rows(mcap, **window)


@pytest.mark.slow
def test_refine_on_a_humble_bag_writes_the_mcaps_trajectory(humble: Path, tmp_path: Path) -> None:
    before = _state(humble)
    outputs = OutputOptions(force=True, mcap=False, report=False)
    refine_into(humble, tmp_path / "db3", outputs=outputs)
    refine_into(DEMO, tmp_path / "mcap", outputs=outputs)
    ours, theirs = (
        read_tum(tmp_path / "db3" / "trajectory.tum"),
        read_tum(tmp_path / "mcap" / "trajectory.tum"),
    )
    assert len(ours) == len(theirs) >= 80
    np.testing.assert_array_equal(ours.stamps_ns, theirs.stamps_ns)
    np.testing.assert_allclose(ours.positions_xyz, theirs.positions_xyz, rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        ours.orientations_quat_xyzw, theirs.orientations_quat_xyzw, rtol=0, atol=1e-9
    )
    assert _state(humble) == before


def test_inspect_reads_a_humble_bag(humble: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["inspect", str(humble)]) == 0
    printed = capsys.readouterr().out
    assert "bag_1.db3" in printed
    assert "/camera/image_raw/compressed" in printed


def test_files_that_overlap_in_time_merge_in_log_time_order(
    tmp_path: Path, demo_rows: list[Row]
) -> None:
    images = {"/camera/image_raw/compressed", "/camera/camera_info"}
    write_humble_bag(DEMO, tmp_path, file_of=lambda _i, topic: int(topic in images), metadata=False)
    rows = _rows(open_recording(tmp_path))
    assert [t for _, t, _ in rows] == sorted(t for _, t, _ in demo_rows)
    assert sorted(rows) == sorted(demo_rows)


def test_empty_definitions_of_known_types_fall_back_to_qrgraphs(
    tmp_path: Path, demo_rows: list[Row]
) -> None:
    """A version-4 layout whose definitions are empty texts ('unknown' encoding) decodes."""
    path = write_humble_bag(DEMO, tmp_path, metadata=False) / "bag_0.db3"
    with sqlite3.connect(path) as db:
        db.execute(
            "CREATE TABLE message_definitions(id INTEGER PRIMARY KEY, topic_type TEXT NOT NULL,"
            " encoding TEXT NOT NULL, encoded_message_definition TEXT NOT NULL,"
            " type_description_hash TEXT NOT NULL)"
        )
        db.execute(
            "INSERT INTO message_definitions (topic_type, encoding, encoded_message_definition,"
            " type_description_hash) SELECT DISTINCT type, 'unknown', '', '' FROM topics"
        )
        db.execute("UPDATE schema SET schema_version = 4, ros_distro = 'jazzy'")
    db.close()
    recording = open_recording(path)
    assert sum(1 for _ in recording.messages()) == len(demo_rows)
    assert recording.findings == []


def test_a_foxy_layout_without_schema_table_or_qos_reads(
    tmp_path: Path, demo_rows: list[Row]
) -> None:
    path = write_humble_bag(DEMO, tmp_path, metadata=False) / "bag_0.db3"
    with sqlite3.connect(path) as db:
        db.execute("DROP TABLE schema")
        db.execute("DROP TABLE metadata")
        db.execute("ALTER TABLE topics DROP COLUMN offered_qos_profiles")
    db.close()
    recording = open_recording(path)
    assert _rows(recording) == demo_rows
    assert sum(1 for _ in recording.messages()) == len(demo_rows)
    assert recording.findings == []


def test_metadata_that_disagrees_and_file_compression_are_reported(
    tmp_path: Path, humble: Path
) -> None:
    folder = tmp_path / "bag"
    shutil.copytree(humble, folder)
    meta = folder / "metadata.yaml"
    total = open_recording(humble).message_count
    meta.write_text(meta.read_text().replace(f"message_count: {total}", "message_count: 7"))
    (mismatch,) = open_recording(folder).findings
    assert (mismatch.kind, mismatch.subject) == ("bag_metadata_mismatch", str(meta))
    assert mismatch.data == {"stated": 7, "found": total}
    meta.write_text(meta.read_text().replace("compression_mode: ''", "compression_mode: FILE"))
    with pytest.raises(RecordingError, match=r"the bag uses rosbag2 file compression"):
        open_recording(folder)


# --------------------------------------------------------------------------- read-only


def test_reading_changes_no_file_and_makes_none() -> None:
    folders = [CDR_TEST, TALKER]
    before = [_state(f) for f in folders]
    for folder in folders:
        recording = open_recording(folder)
        assert len(_rows(recording)) == recording.message_count
        assert sum(1 for _ in recording.messages()) > 0
    assert [_state(f) for f in folders] == before


def test_a_wal_file_is_not_read_and_is_named_in_a_warning(tmp_path: Path) -> None:
    """A recorder that crashed in WAL mode (rosbag2's 'resilient' preset) left a -wal file."""
    live = tmp_path / "live"
    shutil.copytree(CDR_TEST, live)
    db = sqlite3.connect(live / "cdr_test_0.db3")
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA wal_autocheckpoint=0")
    db.execute(
        "INSERT INTO messages (topic_id, timestamp, data) SELECT topic_id, timestamp + 1000000000,"
        " data FROM messages"
    )
    db.commit()
    crashed = tmp_path / "crashed"
    crashed.mkdir()
    for name in ("metadata.yaml", "cdr_test_0.db3", "cdr_test_0.db3-wal"):
        shutil.copy2(live / name, crashed / name)
    db.close()
    before = _state(crashed)
    wal = crashed / "cdr_test_0.db3-wal"
    recording = open_recording(crashed)
    assert _rows(recording) == _rows(open_recording(CDR_TEST))  # the 7 checkpointed messages
    (finding,) = recording.findings
    assert (finding.kind, finding.severity, finding.subject) == (
        "unread_wal_file",
        "warning",
        str(wal),
    )
    assert finding.data == {"bytes": wal.stat().st_size}
    assert "run `sqlite3 COPY.db3 'PRAGMA wal_checkpoint'` on the copy" in finding.message
    assert _state(crashed) == before  # no -shm, no journal, nothing checkpointed


# --------------------------------------------------------------------------- damage


@pytest.fixture(scope="module")
def single(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo as one Humble .db3 file (its rows in the MCAP's file order)."""
    folder = write_humble_bag(DEMO, tmp_path_factory.mktemp("single"), metadata=False)
    return folder / "bag_0.db3"


def _file_order(path: Path) -> list[Row]:
    with sqlite3.connect(f"{path.as_uri()}?mode=ro&immutable=1", uri=True) as db:
        rows = db.execute(
            "SELECT topics.name, timestamp, data FROM messages JOIN topics"
            " ON topics.id = topic_id ORDER BY messages.id"
        ).fetchall()
    db.close()
    return rows


@pytest.mark.parametrize("fraction", [0.01, 0.3, 0.5, 0.8, 0.999])
def test_a_truncated_file_yields_its_first_rows(
    tmp_path: Path, single: Path, fraction: float
) -> None:
    data = single.read_bytes()
    cut = tmp_path / "cut.db3"
    cut.write_bytes(data[: int(len(data) * fraction)])
    before = _state(tmp_path)
    recording = open_recording(cut)
    rows = _rows(recording)
    truncated, *unreadable = recording.damage.items
    kept = truncated.message_id or 0
    assert (truncated.file, truncated.kind) == (cut, "truncated")
    assert recording.damage.files_truncated == 1
    assert truncated.reason.startswith(
        f"truncated at byte {int(len(data) * fraction)} (its header gives {len(data)} bytes"
    )
    order = _file_order(single)
    assert kept < len(order)
    # Rows whose data ran past the cut are skipped, one by one, by their ids.
    assert all(d.kind == "record_skipped" and d.message_id <= kept for d in unreadable)
    lost = {d.message_id for d in unreadable}
    readable = [row for i, row in enumerate(order[:kept], 1) if i not in lost]
    assert rows == sorted(readable, key=lambda row: row[1])  # ties stay in file order
    assert recording.message_count == kept
    assert sum(1 for _ in recording.messages()) == len(rows)
    assert _state(tmp_path) == before
    if not lost:
        assert _rows(open_recording(cut, strict=True)) == rows


def test_a_file_cut_inside_its_first_pages_is_refused(tmp_path: Path, single: Path) -> None:
    cut = tmp_path / "cut.db3"
    cut.write_bytes(single.read_bytes()[:9000])
    with pytest.raises(RecordingError, match=r"cut\.db3: cannot read it as a rosbag2 sqlite3 file"):
        open_recording(cut)


def test_overwritten_bytes_skip_the_message_they_hit(
    tmp_path: Path, single: Path, demo_rows: list[Row]
) -> None:
    data = bytearray(single.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 4096] = b"\xff" * 4096
    path = tmp_path / "bad.db3"
    path.write_bytes(bytes(data))
    recording = open_recording(path)
    rows = _rows(recording)
    (item,) = recording.damage.items
    assert (item.file, item.kind, item.messages_lost) == (path, "record_skipped", 1)
    assert item.message_id is not None
    lost = _file_order(single)[item.message_id - 1]
    assert rows == [row for row in demo_rows if row != lost]
    (finding,) = recording.findings
    assert (finding.kind, finding.subject) == ("damaged_record", str(path))
    assert finding.data == {
        "damage": "record_skipped",
        "offset": 0,
        "bytes_unreadable": 0,
        "messages_lost": 1,
        "message_id": item.message_id,
    }
    assert f"message id {item.message_id} on {lost[0]!r} cannot be read" in finding.message
    assert len(list(recording.messages())) == len(rows)  # reported once
    assert len(recording.damage.items) == 1
    with pytest.raises(
        RecordingError, match=rf"bad\.db3: the data of message id {item.message_id}"
    ):
        _rows(open_recording(path, strict=True))


def test_a_damaged_timestamp_index_loses_no_message(
    tmp_path: Path, single: Path, demo_rows: list[Row]
) -> None:
    with sqlite3.connect(f"{single.as_uri()}?mode=ro", uri=True) as db:
        (root,) = db.execute(
            "SELECT rootpage FROM sqlite_master WHERE name = 'timestamp_idx'"
        ).fetchone()
        (page_size,) = db.execute("PRAGMA page_size").fetchone()
    db.close()
    data = bytearray(single.read_bytes())
    data[(root - 1) * page_size : root * page_size] = b"\x07" * page_size
    path = tmp_path / "index.db3"
    path.write_bytes(bytes(data))
    recording = open_recording(path)
    assert _rows(recording) == demo_rows
    (item,) = recording.damage.items
    assert (item.kind, item.messages_lost) == ("record_skipped", 0)
    assert "its timestamp index cannot be read" in item.reason
    with pytest.raises(RecordingError, match=r"index\.db3: its timestamp index cannot be read"):
        _rows(open_recording(path, strict=True))


def test_a_split_file_that_is_no_bag_is_left_out(tmp_path: Path, humble: Path) -> None:
    folder = tmp_path / "bag"
    shutil.copytree(humble, folder)
    first = _rows(open_recording(folder / "bag_0.db3"))
    (folder / "bag_1.db3").write_bytes(b"not a database at all, just text")
    recording = open_recording(folder)
    assert _rows(recording) == first
    assert recording.damage.files_unreadable == 1
    left_out = recording.findings[0]  # then the metadata's counts, which included it
    assert (left_out.kind, left_out.subject) == ("unreadable_split_file", str(folder / "bag_1.db3"))
    assert left_out.message.startswith(f"{folder / 'bag_1.db3'} is not an SQLite database")
    with pytest.raises(RecordingError, match=r"bag_1\.db3 is not an SQLite database"):
        open_recording(folder / "bag_1.db3")
    other = tmp_path / "other.db3"
    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE notes(x)")
    db.close()
    with pytest.raises(
        RecordingError,
        match=r"other\.db3 is an SQLite database but not a rosbag2 bag: it has tables \['notes'\],"
        r" expected 'topics' and 'messages'",
    ):
        open_recording(other)


def test_rows_of_an_unknown_topic_or_without_an_integer_time_are_counted(tmp_path: Path) -> None:
    path = tmp_path / "talker.db3"
    shutil.copy(TALKER / "talker.db3", path)
    with sqlite3.connect(path) as db:
        db.execute("UPDATE messages SET topic_id = 9 WHERE topic_id = 1")
        (odd,) = db.execute("SELECT MAX(id) FROM messages WHERE topic_id = 3").fetchone()
        db.execute("UPDATE messages SET timestamp = 'soon' WHERE id = ?", (odd,))
    db.close()
    recording = open_recording(path)
    assert [t.message_count for t in recording.topics.values()] == [0, 0, 9]
    assert recording.damage.counts()["messages_lost"] == 11
    assert sorted((f.kind, f.subject, f.data["messages_lost"]) for f in recording.findings) == [
        ("damaged_record", str(path), 1),  # the row whose timestamp is not an integer
        ("undefined_channel_messages", str(path), 10),  # the rows of topic id 9
    ]
    texts = [m.message.data for m in recording.messages()]
    assert texts == [f"Hello, world! {i}" for i in range(9)]


@settings(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), min_size=1, max_size=6),
    keep=st.floats(0.0, 1.0),
)
def test_damaged_db3_bytes_never_crash_the_reader(
    tmp_path_factory: pytest.TempPathFactory, flips: list[tuple[float, int]], keep: float
) -> None:
    data = bytearray((CDR_TEST / "cdr_test_0.db3").read_bytes())
    for where, value in flips:
        data[min(int(where * len(data)), len(data) - 1)] = value
    path = tmp_path_factory.mktemp("damaged") / "f.db3"
    path.write_bytes(bytes(data[: max(1, int(keep * len(data)))]))
    try:
        recording = open_recording(path)
        _rows(recording)
        for _ in recording.messages():
            pass
    except RecordingError:
        pass
