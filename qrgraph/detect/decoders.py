"""QR decoders behind one interface: zxing-cpp, ZBar (pyzbar) and OpenCV.

zxing-cpp is the fastest and finds the most codes (see ``docs/accuracy.md``), so it is the
default: ``auto`` runs it with its local-average binarizer (about 1.2 ms for a 1280x720
frame) and, only when that pass located a symbol it could not read, again with a fixed
threshold (about 0.7 ms), keeping every code either pass found. On rendered frames 7 of
the 8 codes that only the second pass reads were in a frame where the first had such an
unread symbol, and 13-37% of frames needed the second pass. The two passes also
cross-check each other (the detector rejects a symbol they read differently), now only in
those frames. ``all`` always runs both zxing-cpp passes and adds a ZBar pass (the founding
paper's decoder, about 30 ms per frame) for the last few percent of small or oblique
codes. ZBar needs the system library libzbar0; where it is missing, :func:`zbar_problem`
says how to install it, ``zbar`` raises and ``all`` runs without it, with a warning.

Polygons are returned as the library gives them; putting corners into the TL, TR, BR, BL
order of ``docs/conventions.md`` is the detector's job, not this module's.
"""

from __future__ import annotations

import functools
import warnings
from typing import TYPE_CHECKING, Final, Literal, NamedTuple

import cv2
import numpy as np

from qrgraph.errors import QrgraphError

if TYPE_CHECKING:
    from types import ModuleType

    import numpy.typing as npt

DecoderName = Literal["auto", "all", "zxing", "zbar", "opencv"]
DECODERS: Final = ("auto", "all", "zxing", "zbar", "opencv")

ZBAR_INSTALL_HINT = (
    "install the ZBar library: 'sudo apt-get install libzbar0' (Debian/Ubuntu), "
    "'sudo dnf install zbar' (Fedora), 'brew install zbar' (macOS)"
)


class RawCode(NamedTuple):
    """One decoded symbol: payload bytes and its outline (N, 2) in pixels, library order.

    ``modules`` is the symbol's module count when the decoder reports its version.
    """

    payload: bytes
    polygon_px: npt.NDArray[np.float64]
    decoder: str
    modules: int | None = None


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


def decode_zxing(gray: npt.NDArray[np.uint8], *, fixed_threshold: bool = False) -> list[RawCode]:
    """Decode every QR code in a grey image with zxing-cpp.

    Inverted (light on dark) and downscaled searches are off: printed labels are dark on
    light, and the full-resolution pass reads smaller modules. ``fixed_threshold`` swaps the
    local-average binarizer for a fixed threshold. The outline is zxing-cpp's TL, TR, BR,
    BL, and ``modules`` comes from the decoded version.
    """
    return _read_zxing(gray, fixed_threshold=fixed_threshold)[0]


def _read_zxing(
    gray: npt.NDArray[np.uint8], *, fixed_threshold: bool = False
) -> tuple[list[RawCode], int]:
    """:func:`decode_zxing`'s codes, and how many symbols zxing-cpp located but could not read.

    The count comes from the same pass (``return_errors``, at no extra cost): a symbol whose
    finder patterns were found but whose data failed its checks.
    """
    import zxingcpp  # noqa: PLC0415 (heavy import, only where zxing-cpp is used)

    binarizer = (
        zxingcpp.Binarizer.FixedThreshold if fixed_threshold else zxingcpp.Binarizer.LocalAverage
    )
    found = zxingcpp.read_barcodes(
        np.ascontiguousarray(gray),
        formats=zxingcpp.BarcodeFormats(zxingcpp.BarcodeFormat.QRCode),
        try_rotate=True,
        try_downscale=False,
        try_invert=False,
        binarizer=binarizer,
        return_errors=True,
    )
    out = []
    unread = 0
    for code in found:
        if not code.valid:
            unread += 1
            continue
        p = code.position
        corners = (p.top_left, p.top_right, p.bottom_right, p.bottom_left)
        version = str(code.extra.get("Version", "")) if isinstance(code.extra, dict) else ""
        out.append(
            RawCode(
                payload=bytes(code.bytes),
                polygon_px=np.array([(c.x, c.y) for c in corners], dtype=np.float64),
                decoder="zxing",
                modules=17 + 4 * int(version) if version.isdigit() else None,
            )
        )
    return out, unread


def _same_code(a: RawCode, b: RawCode) -> bool:
    """Whether two decoder results are one symbol: their outlines' centres are close."""
    ca, cb = a.polygon_px.mean(axis=0), b.polygon_px.mean(axis=0)
    size = float(np.ptp(a.polygon_px, axis=0).max())
    return bool(np.hypot(*(ca - cb)) < 0.25 * size)


def merge_codes(first: list[RawCode], second: list[RawCode]) -> list[RawCode]:
    """``first`` plus every code of ``second`` at a place where ``first`` found none.

    A code found by both at the same place is kept once, from ``first``, even when the
    payloads differ; the detector compares payloads itself (:func:`disagreements`).
    """
    extra = [b for b in second if not any(_same_code(a, b) for a in first)]
    return [*first, *extra]


def disagreements(first: list[RawCode], second: list[RawCode]) -> list[tuple[RawCode, RawCode]]:
    """Pairs of codes found at the same place by two decoders with different payloads."""
    return [(a, b) for a in first for b in second if _same_code(a, b) and a.payload != b.payload]


def decode_passes(
    gray: npt.NDArray[np.uint8], decoder: DecoderName = "auto"
) -> list[list[RawCode]]:
    """The codes of each decoder pass that ``decoder`` runs, in order (see the docstring)."""
    if decoder == "opencv":
        return [decode_opencv(gray)]
    if decoder == "zbar":
        return [decode_zbar(gray)]
    if decoder == "zxing":
        return [decode_zxing(gray)]
    if decoder not in DECODERS:
        msg = f"unknown decoder {decoder!r}; expected one of {list(DECODERS)}"
        raise QrgraphError(msg)
    first, unread = _read_zxing(gray)
    if decoder == "auto" and unread == 0:
        # every symbol the first pass located was read; the second binarizer then rarely
        # adds a code (docs/accuracy.md, "Decoders on rendered frames")
        return [first]
    passes = [first, decode_zxing(gray, fixed_threshold=True)]
    if decoder == "all":
        if zbar_problem() is None:
            passes.append(decode_zbar(gray))
        else:
            _warn_fallback()
    return passes


def decode(gray: npt.NDArray[np.uint8], decoder: DecoderName = "auto") -> list[RawCode]:
    """Decode QR codes with the chosen decoder; a symbol found by several passes appears once."""
    merged: list[RawCode] = []
    for found in decode_passes(gray, decoder):
        merged = merge_codes(merged, found)
    return merged


@functools.cache
def _warn_fallback() -> None:
    warnings.warn(f"{zbar_problem()}; decoder 'all' runs without ZBar", stacklevel=3)
