"""Damaged recordings made from good ones: cut, flipped and dropped bytes.

Each test damages a copy, opens and reads it, and asserts what was recovered (count, first and
last message), the warning finding (its kind, file and byte offset) and the damage counters.
The expected messages come from the undamaged file, read by the ``mcap`` library itself. Every
input file is hashed before and after (the damaged copies here, the test data in
``conftest.py``), to prove that reading never modifies it.
"""

from __future__ import annotations

import hashlib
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
from mcap.writer import Writer

from qrgraph.api.refine import refine
from qrgraph.errors import RecordingError
from qrgraph.io.recording import Recording, open_recording
from qrgraph.io.writer import RecordingWriter
from qrgraph.types import of_kind

ROOT = Path(__file__).parents[2]
DATA = ROOT / "tests" / "data"
DEMO = ROOT / "recordings" / "demo" / "session.mcap"
TAGSLAM_22 = DATA / "tagslam" / "test_22" / "session.mcap"
WBAG = DATA / "rosbag2" / "rosbag2_py" / "test" / "resources" / "mcap" / "wbag"

Row = tuple[str, int, bytes]


def _digest(paths: list[Path]) -> dict[Path, str]:
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths if p.is_file()}


def _read(path: Path, **options: Any) -> tuple[Recording, list[Row]]:
    """Open and read everything (raw and decoded), proving the files were not touched."""
    files = sorted(path.rglob("*")) if path.is_dir() else [path]
    before = _digest(files)
    recording = open_recording(path, **options)
    rows = [(m.topic, m.log_time_ns, m.data) for m in recording.raw_messages()]
    decoded = sum(1 for _ in recording.messages())
    assert decoded <= len(rows)
    assert _digest(files) == before
    return recording, rows


def _found(recording: Recording) -> list[tuple[str, str, object]]:
    """``(kind, subject, byte offset)`` of each finding of a recording, all warnings."""
    assert all(f.severity == "warning" for f in recording.findings)
    return [(f.kind, f.subject, f.data.get("offset")) for f in recording.findings]


def _file_order(path: Path) -> list[Row]:
    with path.open("rb") as stream:
        reader = make_reader(stream)
        return [
            (c.topic, m.log_time, m.data) for _, c, m in reader.iter_messages(log_time_order=False)
        ]


def _truth(path: Path) -> list[Row]:
    """Messages of an undamaged file as the mcap library reads them, in log-time order."""
    return sorted(_file_order(path), key=lambda row: row[1])


def _chunk_rows(path: Path) -> list[list[Row]]:
    """The messages of each chunk of an undamaged file, counted from its message indexes."""
    data = path.read_bytes()
    rows = _file_order(path)
    out = []
    for chunk in _chunks(path):
        count = sum(
            struct.unpack_from("<I", data, offset + 9 + 2)[0] // 16
            for offset in chunk.message_index_offsets.values()
        )
        out.append(rows[:count])
        rows = rows[count:]
    assert rows == []
    return out


def _chunks(path: Path) -> list[Any]:
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    return list(summary.chunk_indexes)


def _copy(source: Path, tmp_path: Path, name: str | None = None) -> tuple[Path, bytearray]:
    target = tmp_path / (name or source.name)
    shutil.copy(source, target)
    return target, bytearray(target.read_bytes())


def _tiny(path: Path, n: int = 30) -> Path:
    """Odometry at 10 Hz, in chunks of about three messages (11 chunks for 30 messages)."""
    with RecordingWriter(path, chunk_size=2000) as w:
        for i in range(n):
            T = np.eye(4)
            T[0, 3] = float(i)
            w.write_odometry("/odom", 1_000_000_000 + i * 100_000_000, "odom", "base_link", T)
    return path


# --------------------------------------------------------------------------- truncation


@pytest.mark.parametrize(
    ("where", "cut_at", "what"),
    [
        ("mid second chunk", 3_451_064 + 150_000, "the chunk at byte 3451064 is incomplete"),
        ("between records", 3_451_064, "the file ends after the record before byte 3451064"),
        ("mid message index", 3_420_734 + 20, "the record at byte 3420734 is incomplete"),
        ("mid first chunk", 2_000_000, "the chunk at byte 70 is incomplete"),
    ],
)
def test_truncated_demo_keeps_every_complete_message_before_the_cut(
    tmp_path: Path, where: str, cut_at: int, what: str
) -> None:
    chunks = _chunks(DEMO)
    assert [(c.chunk_start_offset, c.chunk_length) for c in chunks] == [
        (70, 3_420_664),
        (3_451_064, 301_275),
    ]
    truth = _truth(DEMO)
    path, data = _copy(DEMO, tmp_path, "cut.mcap")
    path.write_bytes(bytes(data[:cut_at]))
    recording, rows = _read(path)
    assert 0 < len(rows) < len(truth), where
    assert rows == truth[: len(rows)]
    first_chunk = _chunk_rows(DEMO)[0]
    if cut_at >= 3_451_064:
        assert len(rows) >= len(first_chunk)  # the whole first chunk is kept
    (finding,) = recording.findings
    assert (finding.kind, finding.subject) == ("truncated_file", str(path))
    assert what in finding.message
    damage = recording.damage
    assert damage.files_truncated == 1
    assert damage.chunks_skipped == 0
    (item,) = damage.items
    assert (item.file, item.kind) == (path, "truncated")
    assert damage.bytes_unreadable == cut_at - item.offset
    assert (damage.bytes_unreadable > 0) == (where != "between records")
    assert finding.data == {
        "damage": "truncated",
        "offset": item.offset,
        "bytes_unreadable": item.bytes_unreadable,
    }


def test_truncated_mid_chunk_recovers_the_readable_part_of_the_chunk(tmp_path: Path) -> None:
    truth = _truth(DEMO)
    second = _chunk_rows(DEMO)[1]
    path, data = _copy(DEMO, tmp_path, "cut.mcap")
    path.write_bytes(bytes(data[: 3_451_064 + 150_000]))
    recording, rows = _read(path)
    # 150 kB of the second chunk's 301 kB of zstd data give complete messages too.
    from_second = len(rows) - (len(truth) - len(second))
    assert 0 < from_second < len(second)
    (finding,) = recording.findings
    assert (finding.kind, finding.data["offset"]) == ("truncated_file", 3_451_064)
    assert f"({from_second} messages read from it)" in finding.message
    assert rows[-1] == truth[len(rows) - 1]


# --------------------------------------------------------------------------- chunks


def _set_crc(data: bytearray, chunk_offset: int, crc: int) -> None:
    # Chunk body: start u64, end u64, uncompressed size u64, crc u32 (after the 9-byte header).
    struct.pack_into("<I", data, chunk_offset + 9 + 24, crc)


def test_wrong_chunk_crc_skips_and_counts_the_chunk(tmp_path: Path) -> None:
    source = _tiny(tmp_path / "good.mcap")
    truth = _truth(source)
    chunks = _chunks(source)
    bad = chunks[4]
    lost = _chunk_rows(source)[4]
    assert len(lost) == 3
    path, data = _copy(source, tmp_path, "crc.mcap")
    _set_crc(data, bad.chunk_start_offset, 0x12345678)
    path.write_bytes(bytes(data))
    recording, rows = _read(path)
    assert rows == [r for r in truth if r not in lost]
    damage = recording.damage
    assert damage.chunks_skipped == 1
    assert damage.messages_lost == 3
    assert damage.bytes_unreadable == bad.chunk_length
    (item,) = damage.items
    assert (item.file, item.offset, item.kind) == (path, bad.chunk_start_offset, "chunk_skipped")
    (finding,) = recording.findings
    assert (finding.kind, finding.subject) == ("damaged_chunk", str(path))
    assert finding.data == {
        "damage": "chunk_skipped",
        "offset": bad.chunk_start_offset,
        "bytes_unreadable": bad.chunk_length,
        "messages_lost": 3,
    }
    assert "chunk CRC is 0x" in finding.message  # why
    # Reading again neither re-reads nor re-counts the bad chunk.
    assert len(list(recording.raw_messages())) == 27
    assert recording.damage.chunks_skipped == 1
    assert len(recording.findings) == 1
    with pytest.raises(RecordingError, match=r"crc\.mcap: cannot read the records at byte \d+: ch"):
        list(open_recording(path, strict=True).raw_messages())


def test_wrong_chunk_crc_without_a_summary_is_skipped_by_the_scan(tmp_path: Path) -> None:
    source = _tiny(tmp_path / "good.mcap")
    truth = _truth(source)
    chunks = _chunks(source)
    bad = chunks[2]
    path, data = _copy(source, tmp_path, "crc.mcap")
    (good_crc,) = struct.unpack_from("<I", data, bad.chunk_start_offset + 9 + 24)
    _set_crc(data, bad.chunk_start_offset, 1)
    # Cut the summary off: the file ends after its last chunk's message index.
    end = chunks[-1].chunk_start_offset + chunks[-1].chunk_length
    end += 9 + struct.unpack_from("<Q", data, end + 1)[0]
    path.write_bytes(bytes(data[:end]))
    recording, rows = _read(path)
    assert rows == [r for r in truth if r not in _chunk_rows(source)[2]]
    damage = recording.damage
    assert (damage.chunks_skipped, damage.files_truncated) == (1, 1)
    assert damage.bytes_unreadable == bad.chunk_length
    assert _found(recording) == [
        ("damaged_chunk", str(path), bad.chunk_start_offset),
        ("truncated_file", str(path), end),
    ]
    assert recording.findings[0].message.endswith(
        f"chunk CRC is {good_crc:#010x}, its header says 0x00000001"
    )


def test_corrupt_compressed_data_in_the_demo_skips_its_second_chunk(tmp_path: Path) -> None:
    truth = _truth(DEMO)
    _, second = _chunks(DEMO)
    first_rows, second_rows = _chunk_rows(DEMO)
    path, data = _copy(DEMO, tmp_path, "zstd.mcap")
    data[3_600_000:3_600_100] = bytes(100)  # inside the zstd data of the second chunk
    path.write_bytes(bytes(data))
    recording, rows = _read(path)
    assert rows == first_rows
    assert len(rows) == len(truth) - len(second_rows) > 1500
    assert rows[-1][1] <= second.message_start_time
    damage = recording.damage
    assert damage.chunks_skipped == 1
    assert damage.messages_lost == len(second_rows)
    assert damage.bytes_unreadable == 301_275
    (finding,) = recording.findings
    assert (finding.kind, finding.subject) == ("damaged_chunk", str(path))
    assert finding.data == {
        "damage": "chunk_skipped",
        "offset": 3_451_064,
        "bytes_unreadable": 301_275,
        "messages_lost": damage.messages_lost,
    }


def _rename_compression(data: bytearray, old: bytes, new: bytes, *, first_only: bool) -> None:
    pattern = struct.pack("<I", len(old)) + old
    replacement = struct.pack("<I", len(new)) + new
    start = 0
    while (at := data.find(pattern, start)) >= 0:
        data[at : at + len(pattern)] = replacement
        start = at + len(pattern)
        if first_only:
            return


def test_unknown_chunk_compression_is_a_clear_error(tmp_path: Path) -> None:
    path, data = _copy(TAGSLAM_22, tmp_path, "brotli.mcap")
    _rename_compression(data, b"zstd", b"brot", first_only=False)  # chunk and its index
    struct.pack_into("<I", data, len(data) - 8 - 4, 0)  # no summary CRC: the summary is read
    path.write_bytes(bytes(data))
    with pytest.raises(
        RecordingError,
        match=r"brotli\.mcap: the chunk at byte 44 uses compression 'brot', which qrgraph"
        r" cannot read \(expected '', 'zstd' or 'lz4'\)$",
    ):
        open_recording(path)
    # Without the summary, the scan meets the chunk first and says the same.
    path.write_bytes(bytes(data[:10_000]))
    with pytest.raises(RecordingError, match=r"the chunk at byte 44 uses compression 'brot'"):
        open_recording(path)


def test_a_damaged_compression_name_after_good_chunks_is_damage(tmp_path: Path) -> None:
    source = _tiny(tmp_path / "good.mcap")
    truth = _truth(source)
    chunks = _chunks(source)
    path, data = _copy(source, tmp_path, "name.mcap")
    name_at = chunks[5].chunk_start_offset + 9 + 32
    assert data[name_at : name_at + 4] == b"zstd"
    data[name_at : name_at + 4] = b"zstc"  # the summary still says zstd
    path.write_bytes(bytes(data))
    recording, rows = _read(path)
    assert rows == [r for r in truth if r not in _chunk_rows(source)[5]]
    assert recording.damage.chunks_skipped == 1
    assert _found(recording) == [("damaged_chunk", str(path), chunks[5].chunk_start_offset)]
    assert "chunk compression 'zstc' is a damaged name" in recording.findings[0].message


def test_a_damaged_magic_or_first_compression_name_is_damage_too(tmp_path: Path) -> None:
    source = _tiny(tmp_path / "good.mcap")
    truth = _truth(source)
    first = _chunks(source)[0]
    path, data = _copy(source, tmp_path, "first.mcap")
    data[1] = ord("N")  # \x89NCAP0\r\n
    name_at = first.chunk_start_offset + 9 + 32
    data[name_at + 2] = ord("x")  # zsxd: the first chunk, which defines the channel
    data[len(data) - 8 - 4] ^= 0xFF  # the footer's summary CRC: the file is scanned
    path.write_bytes(bytes(data))
    recording, rows = _read(path)
    assert rows == []  # the first chunk held the only Channel record
    damage = recording.damage
    assert (damage.records_skipped, damage.chunks_skipped, damage.messages_skipped) == (1, 1, 29)
    assert damage.messages_lost == 29
    assert _found(recording)[:3] == [
        ("damaged_record", str(path), 0),  # the magic
        ("damaged_summary", str(path), recording.findings[1].data["offset"]),
        ("damaged_chunk", str(path), 70),
    ]
    assert "its magic is damaged" in recording.findings[0].message
    assert "chunk compression 'zsxd' is a damaged name" in recording.findings[2].message
    assert len(truth) == 30


# --------------------------------------------------------------------------- records


def _string_cdr(text: str) -> bytes:
    raw = text.encode() + b"\x00"
    return b"\x00\x01\x00\x00" + struct.pack("<I", len(raw)) + raw


def _loose(path: Path, n: int = 10, cut_short: frozenset[int] = frozenset()) -> list[int]:
    """``n`` loose String messages on /a and /b; returns the byte offset of each message.

    The messages in ``cut_short`` have their CDR data cut after 6 bytes, inside a length.
    """
    with path.open("wb") as stream:
        writer = Writer(stream, use_chunking=False)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data\n")
        a = writer.register_channel("/a", "cdr", schema)
        b = writer.register_channel("/b", "cdr", schema)
        for i in range(n):
            cdr = _string_cdr(f"m{i}")
            cdr = cdr[:6] if i in cut_short else cdr
            writer.add_message(a if i % 2 == 0 else b, 100 * i, cdr, 100 * i)
        writer.finish()
    data = path.read_bytes()
    offsets = []
    start = 0
    for i in range(n):
        cdr = _string_cdr(f"m{i}")
        at = data.index(cdr[:6] if i in cut_short else cdr, start) - 9 - 22
        offsets.append(at)
        start = at + 1
    return offsets


def test_a_flipped_string_length_still_decodes_leniently(tmp_path: Path) -> None:
    path = tmp_path / "loose.mcap"
    offsets = _loose(path)
    data = bytearray(path.read_bytes())
    struct.pack_into("<I", data, offsets[3] + 9 + 22 + 4, 0xFFFF)  # string length of m3
    path.write_bytes(bytes(data))
    recording, _rows = _read(path)
    # mcap_ros2 reads a string up to the end of the data when its length runs past it; the
    # flip cannot be seen without a chunk CRC, and the other messages are untouched.
    texts = [m.message.data for m in recording.messages()]
    assert texts == [f"m{i}" if i != 3 else "m3\x00" for i in range(10)]
    assert not recording.damage.damaged


def test_an_undecodable_message_is_skipped_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "loose.mcap"
    offsets = _loose(path, cut_short=frozenset({3}))
    recording, rows = _read(path)
    assert len(rows) == 10  # the bytes are all there
    texts = [m.message.data for m in recording.messages()]
    assert texts == [f"m{i}" for i in range(10) if i != 3]
    assert recording.damage.messages_skipped == 1
    assert recording.damage.messages_lost == 1
    (finding,) = recording.findings
    assert (finding.kind, finding.subject) == ("undecodable_message", "/b")
    assert finding.data == {
        "damage": "message_skipped",
        "offset": offsets[0],  # the run of loose records it is in
        "bytes_unreadable": recording.damage.bytes_unreadable,
        "file": str(path),
        "messages_lost": 1,
        "log_time_ns": 300,
    }
    # no session: the log time itself in seconds
    assert "std_msgs/msg/String message on '/b' logged at 0.000000300 s" in finding.message
    with pytest.raises(RecordingError, match=r"message on '/b' logged at 0\.000000300 s"):
        list(open_recording(path, strict=True).messages())


def test_many_undecodable_messages_are_counted_but_warned_about_once(tmp_path: Path) -> None:
    path = tmp_path / "loose.mcap"
    offsets = _loose(path, n=40, cut_short=frozenset(range(1, 40, 2)))  # every /b message
    recording, rows = _read(path)
    assert len(rows) == 40
    assert [m.message.data for m in recording.messages()] == [f"m{i}" for i in range(0, 40, 2)]
    damage = recording.damage
    assert (damage.messages_skipped, damage.messages_lost, len(damage.items)) == (20, 20, 4)
    assert damage.items[-1].reason == (
        f"17 more messages on '/b' cannot be decoded (the first in the records at byte"
        f" {offsets[0]})"
    )
    assert [f.kind for f in recording.findings] == [
        *["undecodable_message"] * 3,
        "more_undecodable_messages",
    ]
    assert recording.findings[-1].subject == "/b"


def test_a_message_of_an_undefined_channel_is_skipped_and_counted(tmp_path: Path) -> None:
    path = tmp_path / "loose.mcap"
    offsets = _loose(path)
    data = bytearray(path.read_bytes())
    struct.pack_into("<H", data, offsets[4] + 9, 7)  # m4 now refers to channel 7
    path.write_bytes(bytes(data))
    recording, rows = _read(path)
    assert [r[1] for r in rows] == [100 * i for i in range(10) if i != 4]
    damage = recording.damage
    assert (damage.messages_skipped, damage.messages_lost) == (1, 1)
    assert _found(recording) == [("undefined_channel_messages", str(path), offsets[4])]
    assert recording.findings[0].data["messages_lost"] == 1


def test_a_dropped_channel_record_loses_only_its_messages(tmp_path: Path) -> None:
    path = tmp_path / "loose.mcap"
    offsets = _loose(path)
    data = bytearray(path.read_bytes())
    # The two Channel records (opcode 0x04) come right before the first message.
    second_channel = data.rindex(b"\x04", 0, offsets[0])
    while struct.unpack_from("<Q", data, second_channel + 1)[0] + 9 + second_channel != offsets[0]:
        second_channel = data.rindex(b"\x04", 0, second_channel)
    del data[second_channel : offsets[0]]  # channel 2 (/b) is gone
    path.write_bytes(bytes(data))
    recording, rows = _read(path)
    assert [r[1] for r in rows] == [0, 200, 400, 600, 800]  # /a
    assert (recording.damage.messages_lost, recording.damage.messages_skipped) == (5, 5)
    assert recording.damage.summaries_unusable == 1  # its offsets no longer fit
    first_b = offsets[1] - (offsets[0] - second_channel)
    assert _found(recording)[-1] == ("undefined_channel_messages", str(path), first_b)
    assert recording.findings[-1].data["messages_lost"] == 5


def test_a_dropped_chunk_is_found_by_the_scan(tmp_path: Path) -> None:
    source = _tiny(tmp_path / "good.mcap")
    truth = _truth(source)
    chunks = _chunks(source)
    drop = chunks[3]
    path, data = _copy(source, tmp_path, "drop.mcap")
    del data[drop.chunk_start_offset : drop.chunk_start_offset + drop.chunk_length]
    path.write_bytes(bytes(data))
    recording, rows = _read(path)
    assert rows == [r for r in truth if r not in _chunk_rows(source)[3]]
    assert recording.damage.summaries_unusable == 1
    assert recording.damage.chunks_skipped == 0  # a chunk removed whole leaves no trace
    assert recording.findings[0].kind == "damaged_summary"


def test_a_flipped_summary_byte_is_caught_by_its_crc(tmp_path: Path) -> None:
    truth = _truth(DEMO)
    path, data = _copy(DEMO, tmp_path, "summary.mcap")
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)
    data[summary_start + 40] ^= 0x55
    path.write_bytes(bytes(data))
    recording, rows = _read(path)
    assert rows == truth
    damage = recording.damage
    assert damage.summaries_unusable == 1
    assert (damage.messages_lost, damage.bytes_unreadable, damage.chunks_skipped) == (0, 0, 0)
    assert _found(recording) == [("damaged_summary", str(path), summary_start)]
    assert recording.findings[0].message.endswith("; the file was scanned")


def test_a_damaged_chunk_length_loses_the_framing_of_what_follows(tmp_path: Path) -> None:
    source = _tiny(tmp_path / "good.mcap")
    truth = _truth(source)
    chunks = _chunks(source)
    bad = chunks[6]
    path, data = _copy(source, tmp_path, "length.mcap")
    struct.pack_into("<Q", data, bad.chunk_start_offset + 1, 1 << 40)
    path.write_bytes(bytes(data))
    recording, rows = _read(path)
    before = [r for r in truth if r[1] < bad.message_start_time]
    assert rows[: len(before)] == before
    assert rows == truth[: len(rows)]  # the damaged chunk's own messages may be read too
    damage = recording.damage
    assert damage.records_skipped == 1
    assert damage.bytes_unreadable == len(data) - bad.chunk_start_offset
    assert _found(recording)[-1] == ("framing_lost", str(path), bad.chunk_start_offset)
    assert recording.findings[-1].data["bytes_unreadable"] == len(data) - bad.chunk_start_offset


# --------------------------------------------------------------------------- rosbag2 folders


def _wbag(tmp_path: Path) -> Path:
    folder = tmp_path / "wbag"
    shutil.copytree(WBAG, folder)
    return folder


def _wbag_truth() -> list[list[Row]]:
    return [_truth(WBAG / f"wbag_{i}.mcap") for i in range(5)]


def test_a_missing_split_file_is_left_out_and_named(tmp_path: Path) -> None:
    folder = _wbag(tmp_path)
    (folder / "wbag_2.mcap").unlink()
    truth = _wbag_truth()
    recording, rows = _read(folder)
    want = sorted([r for i in (0, 1, 3, 4) for r in truth[i]], key=lambda r: r[1])
    assert len(rows) == 6074 - 1240 == len(want)
    assert [r[1] for r in rows] == [r[1] for r in want]
    assert [p.name for p in recording.files] == [
        "wbag_0.mcap",
        "wbag_1.mcap",
        "wbag_3.mcap",
        "wbag_4.mcap",
    ]
    assert recording.damage.files_missing == 1
    assert recording.damage.items[0].file == folder / "wbag_2.mcap"
    missing, total = recording.findings[:2]
    assert (missing.kind, missing.subject) == ("missing_split_file", str(folder / "wbag_2.mcap"))
    assert missing.message.startswith(  # names the metadata, the file and the folder
        f"{folder / 'metadata.yaml'} lists 'wbag_2.mcap', which is not in {folder}"
    )
    assert (total.kind, total.subject) == ("bag_metadata_mismatch", str(folder / "metadata.yaml"))
    assert total.data == {"stated": 6074, "found": 4834}


def test_damaged_split_files_lose_only_their_damage(tmp_path: Path) -> None:
    folder = _wbag(tmp_path)
    truth = _wbag_truth()
    (folder / "wbag_1.mcap").write_bytes(b"not an mcap file at all")
    cut = folder / "wbag_3.mcap"
    cut.write_bytes(cut.read_bytes()[:5_000])  # its only chunk is at byte 45
    flipped = folder / "wbag_4.mcap"
    data = bytearray(flipped.read_bytes())
    data[3000:3050] = bytes(50)  # inside the zstd data of its only chunk
    flipped.write_bytes(bytes(data))
    recording, rows = _read(folder)
    from_3 = [r for r in rows if truth[3][0][1] <= r[1] <= truth[3][-1][1]]
    # zstd decodes whole blocks: the cut falls in the first block, so nothing of it is read.
    assert from_3 == []
    assert len(rows) == len(truth[0]) + len(truth[2]) + len(from_3)
    damage = recording.damage
    assert damage.counts() == damage.counts() | {
        "files_unreadable": 1,
        "files_truncated": 1,
        "chunks_skipped": 1,
        "messages_lost": 1108,
    }
    found = _found(recording)
    assert found[0] == ("unreadable_split_file", str(folder / "wbag_1.mcap"), 0)
    assert recording.findings[0].message.startswith(f"{folder / 'wbag_1.mcap'} is not an MCAP file")
    assert ("truncated_file", str(cut), 45) in found
    assert ("damaged_chunk", str(flipped), 45) in found
    (truncated,) = of_kind(recording.findings, "truncated_file")
    assert truncated.data["bytes_unreadable"] == 5000 - 45


def test_a_bag_with_every_file_gone_is_an_error(tmp_path: Path) -> None:
    folder = _wbag(tmp_path)
    for i in range(5):
        (folder / f"wbag_{i}.mcap").write_bytes(b"")
    with pytest.raises(RecordingError, match=r"none of the files of .*wbag is an MCAP file"):
        open_recording(folder)
    meta = yaml.safe_load((folder / "metadata.yaml").read_text())
    assert len(meta["rosbag2_bagfile_information"]["relative_file_paths"]) == 5


# --------------------------------------------------------------------------- fuzzing


_FUZZ_SOURCE: dict[str, tuple[bytes, list[Row]]] = {}


def _fuzz_source(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, list[Row]]:
    if not _FUZZ_SOURCE:
        path = _tiny(tmp_path_factory.mktemp("fuzz") / "good.mcap", n=20)
        _FUZZ_SOURCE["tiny"] = (path.read_bytes(), _truth(path))
    return _FUZZ_SOURCE["tiny"]


@pytest.mark.slow
@settings(max_examples=300, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    flips=st.lists(st.tuples(st.floats(0, 1), st.integers(1, 255)), min_size=1, max_size=3),
    keep=st.floats(0.3, 1.0),
)
def test_flipped_bytes_lose_nothing_silently(
    tmp_path_factory: pytest.TempPathFactory, flips: list[tuple[float, int]], keep: float
) -> None:
    data, truth = _fuzz_source(tmp_path_factory)
    damaged = bytearray(data)
    for where, mask in flips:
        damaged[min(int(where * len(damaged)), len(damaged) - 1)] ^= mask
    path = tmp_path_factory.mktemp("flipped") / "f.mcap"
    path.write_bytes(bytes(damaged[: max(8, int(keep * len(damaged)))]))
    try:
        recording, rows = _read(path)
    except RecordingError:
        return  # a clear error (not MCAP, unknown compression): nothing is claimed
    remaining = list(truth)
    for row in rows:  # every message read is an original one (chunks have CRCs)
        assert row in remaining
        remaining.remove(row)
    assert [r[1] for r in rows] == sorted(r[1] for r in rows)
    if remaining:  # what is lost is reported
        assert recording.damage.damaged
        assert recording.findings


@pytest.mark.slow
def test_refine_reports_the_frames_it_cannot_read(tmp_path: Path, rewrite_recording: Any) -> None:
    # before 2026-12-20 (second session) refine skipped and counted them in summary.json's
    # "detection", but said nothing
    kept = {"images": 0}

    def every_tenth_cut(topic: str, message: Any) -> None:
        if topic == "/camera/image_raw/compressed":
            kept["images"] += 1
            if kept["images"] % 10 == 0:
                message.data = bytes(message.data[:200])

    damaged = tmp_path / "damaged.mcap"
    rewrite_recording(DEMO, damaged, every_tenth_cut)
    result = refine(damaged)
    (warning,) = of_kind(result.findings, "frames_unreadable")
    assert warning.severity == "warning"
    assert warning.message.startswith("9 camera frames skipped, unreadable (")
    assert result.summary.detection is not None
    assert result.summary.detection["frames"] == 81
