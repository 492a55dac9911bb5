"""QR decoders behind one interface: ZBar (pyzbar) and OpenCV.

ZBar needs the system library libzbar0. Where it is missing, :func:`zbar_problem` says how to
install it, and ``decoder="auto"`` falls back to OpenCV's decoder with a warning.

Polygons are returned as the library gives them; putting corners into the TL, TR, BR, BL
order of ``docs/conventions.md`` is the detector's job, not this module's.
"""

from __future__ import annotations

import functools
import warnings
from typing import TYPE_CHECKING, Literal, NamedTuple

import cv2
import numpy as np

from qrgraph.errors import QrgraphError

if TYPE_CHECKING:
    from types import ModuleType

    import numpy.typing as npt

DecoderName = Literal["auto", "zbar", "opencv"]

ZBAR_INSTALL_HINT = (
    "install the ZBar library: 'sudo apt-get install libzbar0' (Debian/Ubuntu), "
    "'sudo dnf install zbar' (Fedora), 'brew install zbar' (macOS)"
)


class RawCode(NamedTuple):
    """One decoded symbol: payload bytes and its outline (N, 2) in pixels, library order."""

    payload: bytes
    polygon_px: npt.NDArray[np.float64]
    decoder: str


@functools.cache
def _pyzbar() -> tuple[ModuleType | None, str | None]:
    try:
        from pyzbar import pyzbar  # noqa: PLC0415 (optional system dependency)
    except ImportError as err:
        return None, f"ZBar is unavailable ({err}); {ZBAR_INSTALL_HINT}"
    return pyzbar, None


def zbar_problem() -> str | None:
    """Why ZBar cannot be used, with how to install it; None when it works."""
    return _pyzbar()[1]


def decode_zbar(gray: npt.NDArray[np.uint8]) -> list[RawCode]:
    """Decode every QR code in a grey image with ZBar."""
    pyzbar, problem = _pyzbar()
    if pyzbar is None:
        raise QrgraphError(str(problem))
    found = pyzbar.decode(gray, symbols=[pyzbar.ZBarSymbol.QRCODE])
    return [
        RawCode(
            payload=bytes(sym.data),
            polygon_px=np.array([(p.x, p.y) for p in sym.polygon], dtype=np.float64),
            decoder="zbar",
        )
        for sym in found
    ]


def decode_opencv(gray: npt.NDArray[np.uint8]) -> list[RawCode]:
    """Decode every QR code in a grey image with OpenCV's ``QRCodeDetector``.

    OpenCV returns payloads as text; they are re-encoded to bytes as UTF-8, and a payload
    OpenCV cannot decode to text is dropped (the detector reports it).
    """
    detector = cv2.QRCodeDetector()
    try:
        ok, texts, points, _ = detector.detectAndDecodeMulti(gray)
        if not (ok and points is not None and any(texts)):
            # The multi-code path misses codes that the single-code path reads.
            text, quad, _ = detector.detectAndDecode(gray)
            ok, texts = bool(text), [text]
            points = None if quad is None else quad[:1]
    except UnicodeDecodeError:
        return []
    if not ok or points is None:
        return []
    return [
        RawCode(payload=text.encode(), polygon_px=np.asarray(quad, np.float64), decoder="opencv")
        for text, quad in zip(texts, points, strict=True)
        if text
    ]


def decode(gray: npt.NDArray[np.uint8], decoder: DecoderName = "auto") -> list[RawCode]:
    """Decode QR codes with the chosen decoder; ``auto`` is ZBar, else OpenCV with a warning."""
    if decoder == "opencv":
        return decode_opencv(gray)
    if decoder == "zbar" or zbar_problem() is None:
        return decode_zbar(gray)
    _warn_fallback()
    return decode_opencv(gray)


@functools.cache
def _warn_fallback() -> None:
    warnings.warn(f"{zbar_problem()}; falling back to OpenCV's QR decoder", stacklevel=3)
