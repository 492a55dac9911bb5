"""Every test of the reliability suite proves that its input files are never modified."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from collections.abc import Iterator

ROOT = Path(__file__).parents[2]
INPUTS = sorted(
    [
        ROOT / "recordings" / "demo" / "session.mcap",
        *(ROOT / "tests" / "data").rglob("*.mcap"),
        *(ROOT / "tests" / "data").rglob("metadata.yaml"),
    ]
)


def digest(paths: list[Path]) -> dict[Path, str]:
    """SHA-256 of each file."""
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths if p.is_file()}


@pytest.fixture(autouse=True)
def _inputs_are_never_modified() -> Iterator[None]:
    before = digest(INPUTS)
    assert len(before) > 20
    yield
    assert digest(INPUTS) == before
