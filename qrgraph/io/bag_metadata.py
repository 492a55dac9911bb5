"""Read a rosbag2 folder's ``metadata.yaml``: the bag's files, and what the metadata says.

:func:`bag_files` lists the split files of a folder (its ``.mcap`` files, else its ``.db3``
files, when it has no metadata), refuses storages and rosbag2 compression that qrgraph cannot
read, and reports a listed file that is missing as damage rather than failing, unless every
one is. :func:`metadata_findings` compares the message counts the metadata states with what
the files hold.
"""

from __future__ import annotations

import os
import re
from typing import TYPE_CHECKING, Any

import yaml

from qrgraph.errors import RecordingError, shorten
from qrgraph.io.storage import Damage
from qrgraph.types import warning

if TYPE_CHECKING:
    from pathlib import Path

    from qrgraph.io.storage import TopicInfo
    from qrgraph.types import Finding


def _natural_key(path: Path) -> list[Any]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def _read_metadata(path: Path) -> dict[str, Any]:
    try:
        document = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as err:
        msg = f"{path}: not valid YAML: {err}"
        raise RecordingError(msg) from err
    except RecursionError as err:
        msg = f"{path}: nested too deeply to read; expected a rosbag2 metadata.yaml"
        raise RecordingError(msg) from err
    info = document.get("rosbag2_bagfile_information") if isinstance(document, dict) else None
    if not isinstance(info, dict):
        msg = f"{path}: expected a mapping 'rosbag2_bagfile_information', found {document!r:.80}"
        raise RecordingError(msg)
    return info


def bag_files(
    folder: Path,
) -> tuple[list[Path], dict[str, Any] | None, list[Finding], list[Damage]]:
    """Files of a rosbag2 folder, its metadata (if any), findings and the files it lacks."""
    metadata_path = folder / "metadata.yaml"
    if not metadata_path.exists():
        files = sorted(folder.glob("*.mcap"), key=_natural_key) or sorted(
            folder.glob("*.db3"), key=_natural_key
        )
        if not files:
            msg = f"{folder} holds neither metadata.yaml nor any .mcap or .db3 file"
            raise RecordingError(msg)
        return files, None, [], []
    info = _read_metadata(metadata_path)
    storage = str(info.get("storage_identifier", ""))
    listed = info.get("relative_file_paths") or []
    if not isinstance(listed, list):
        msg = f"{metadata_path}: relative_file_paths must be a list, found {listed!r:.80}"
        raise RecordingError(msg)
    relative = [str(p) for p in listed]
    if storage not in ("mcap", "sqlite3", ""):
        msg = (
            f"{metadata_path}: storage_identifier is {storage!r}; qrgraph reads 'mcap' and"
            " 'sqlite3'"
        )
        raise RecordingError(msg)
    mode = str(info.get("compression_mode") or "").lower()
    if mode not in ("", "none"):
        msg = (
            f"{metadata_path}: the bag uses rosbag2 {mode} compression"
            f" ({info.get('compression_format')}); qrgraph reads uncompressed bags (MCAP's own"
            " chunk compression is fine). Convert it with `ros2 bag convert` and"
            " `compression_mode: none` in the output options"
        )
        raise RecordingError(msg)
    if not relative:
        pattern = "*.db3" if storage == "sqlite3" else "*.mcap"
        listless = warning(
            "bag_metadata_lists_no_files",
            f"{metadata_path} lists no relative_file_paths; using every {pattern} file",
            str(metadata_path),
            pattern=pattern,
        )
        return sorted(folder.glob(pattern), key=_natural_key), info, [listless], []
    files, missing = _listed_files(folder, relative, metadata_path)
    return files, info, [], missing


def _listed_files(
    folder: Path, relative: list[str], metadata_path: Path
) -> tuple[list[Path], list[Damage]]:
    """The listed files that exist, and the missing ones as damage (all missing raises)."""
    resolved = {name: _resolve_bag_file(folder, name, metadata_path) for name in relative}
    files = [path for path in resolved.values() if path is not None]
    missing = [name for name, path in resolved.items() if path is None]
    if not missing:
        return files, []
    present = sorted(p.name for p in folder.iterdir())
    if not files:
        msg = (
            f"{metadata_path} lists {missing[0]!r}, which is not in {folder}; files present:"
            f" {present}"
        )
        raise RecordingError(msg)
    return files, [
        Damage(
            folder / name,
            0,
            "file_missing",
            f"{metadata_path} lists {name!r}, which is not in {folder}; reading the other"
            f" {len(files)} files (files present: {present})",
        )
        for name in missing
    ]


def _resolve_bag_file(folder: Path, name: str, metadata_path: Path) -> Path | None:
    """The listed file ``name`` in ``folder``, None if missing; one outside it is refused.

    rosbag2 lists a file by its name, or (older versions) by the bag folder's name and its
    name, so ``name`` is looked up in the folder and beside it; either way the file must be
    inside the folder, so that a metadata.yaml cannot make qrgraph open any other file.
    """
    inside = os.path.normpath(folder.absolute()) + os.sep  # lexically: no climbing out with ..
    candidates = [folder / name, folder.parent / name]
    within = [c for c in candidates if os.path.normpath(c.absolute()).startswith(inside)]
    if not within:
        msg = (
            f"{metadata_path}: relative_file_paths entry {shorten(name)!r} is outside the bag"
            f" folder {folder}; expected the name of a file in it"
        )
        raise RecordingError(msg)
    for candidate in within:
        if candidate.is_file():
            return candidate
    return None


def metadata_findings(
    metadata_path: Path, info: dict[str, Any], topics: dict[str, TopicInfo]
) -> list[Finding]:
    """Where ``metadata.yaml`` disagrees with the files on message counts, as warnings.

    Each is a ``bag_metadata_mismatch`` about the metadata file (the total) or a topic, with
    the count ``stated`` and the count ``found`` in the files.
    """
    findings: list[Finding] = []
    total = sum(t.message_count for t in topics.values())
    stated = info.get("message_count")
    if isinstance(stated, int) and stated != total:
        findings.append(
            warning(
                "bag_metadata_mismatch",
                f"{metadata_path} says {stated} messages; the files hold {total}",
                str(metadata_path),
                stated=stated,
                found=total,
            )
        )
    entries = info.get("topics_with_message_count") or []
    if not isinstance(entries, list):
        msg = (
            f"{metadata_path}: topics_with_message_count must be a list, found"
            f" {shorten(repr(entries))}"
        )
        raise RecordingError(msg)
    for entry in entries:
        meta = entry.get("topic_metadata") if isinstance(entry, dict) else None
        if not isinstance(meta, dict):
            continue
        name, count = meta.get("name"), entry.get("message_count")
        if not isinstance(name, str):
            msg = (
                f"{metadata_path}: topics_with_message_count[].topic_metadata.name must be a"
                f" topic name (a string), found {shorten(repr(name))}"
            )
            raise RecordingError(msg)
        found = topics[name].message_count if name in topics else 0
        if isinstance(count, int) and count != found:
            findings.append(
                warning(
                    "bag_metadata_mismatch",
                    f"{metadata_path} says {count} messages on {name!r}; the files hold {found}",
                    str(name),
                    stated=count,
                    found=found,
                    metadata=str(metadata_path),
                )
            )
    return findings
