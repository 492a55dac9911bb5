"""QR decoders behind one interface: zxing-cpp, ZBar (pyzbar) and OpenCV.

zxing-cpp is the fastest and finds the most codes (see ``docs/accuracy.md``, "Decoders"), so
it is the default: ``auto`` runs it with its local-average binarizer and, only when that pass
located a symbol it could not read, again with a fixed threshold, keeping every code either
pass found. The codes that only the second pass reads are nearly all in such frames, so the
other frames are spared it. The two passes also cross-check each other (the detector rejects
a symbol they read differently) in the frames where both run.

In a frame where the first pass read nothing, the inverted image is read too (codes marked
``inverted``), so that a light-on-dark label is found; the detector orders and refines such
a code in the inverted image.

In the same frames a third pass, :func:`decode_located`, reads again around every located
but unread symbol that lies outside the codes found: zxing-cpp keeps only the 256 most
square-looking triplets of finder patterns in a frame, so an oblique code's triplet loses
to triplets made of other codes' patterns, and most obliquely seen codes it misses are read
once the codes found are painted out, the frame is cropped around the unread symbol and
the crop is squashed along its longer axis so that the symbol looks square again (the
unread symbol's outline gives that axis). ``all`` always runs the zxing-cpp passes and
adds a ZBar pass (the founding paper's decoder, far slower) for the last few small or oblique
codes. ZBar needs the system library libzbar0; where it is missing, :func:`zbar_problem` says
how to install it, ``zbar`` raises and ``all`` runs without it, with a warning.

Polygons are returned as the library gives them (for the third pass, mapped back to the
frame's pixels); putting corners into the TL, TR, BR, BL order of ``docs/conventions.md``
is the detector's job, not this module's.
"""

from __future__ import annotations

import functools
import warnings
from typing import TYPE_CHECKING, Any, Final, Literal, NamedTuple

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

    ``modules`` is the symbol's module count when the decoder reports its version;
    ``inverted`` says the symbol was read light on dark (in the inverted image).
    """

    payload: bytes
    polygon_px: npt.NDArray[np.float64]
    decoder: str
    modules: int | None = None
    inverted: bool = False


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


def decode_zxing(
    gray: npt.NDArray[np.uint8], *, fixed_threshold: bool = False, inverted: bool = False
) -> list[RawCode]:
    """Decode every QR code in a grey image with zxing-cpp.

    zxing-cpp's own inverted and downscaled searches are off: the full-resolution pass
    reads smaller modules, and ``inverted`` reads light-on-dark symbols by decoding the
    inverted image (its codes are marked ``inverted``), which :func:`decode_passes` asks for
    only in frames where nothing else was read. ``fixed_threshold`` swaps the local-average
    binarizer for a fixed threshold. The outline is zxing-cpp's TL, TR, BR, BL, and
    ``modules`` comes from the decoded version.
    """
    if inverted:
        codes = _read_zxing(np.bitwise_not(gray), fixed_threshold=fixed_threshold)[0]
        return [c._replace(inverted=True) for c in codes]
    return _read_zxing(gray, fixed_threshold=fixed_threshold)[0]


def _read_zxing(
    gray: npt.NDArray[np.uint8], *, fixed_threshold: bool = False
) -> tuple[list[RawCode], list[npt.NDArray[np.float64]]]:
    """:func:`decode_zxing`'s codes, and the outlines (4, 2) of symbols located but not read.

    The unread symbols come from the same pass (``return_errors``, at no extra cost): a
    symbol whose finder patterns were found but whose data failed its checks. Most are a
    single finder pattern that zxing-cpp tried as a Micro QR code; rectangular rMQR
    attempts are counted too, with an empty outline, since their shape says nothing about
    a square symbol's.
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
    unread = []
    for code in found:
        p = code.position
        corners = (p.top_left, p.top_right, p.bottom_right, p.bottom_left)
        if not code.valid:
            rectangular = code.format == zxingcpp.BarcodeFormat.RMQRCode
            unread.append(np.array([] if rectangular else [(c.x, c.y) for c in corners], float))
            continue
        version = str(code.extra.get("Version", "")) if isinstance(code.extra, dict) else ""
        out.append(
            RawCode(
                payload=_payload_bytes(code),
                polygon_px=np.array([(c.x, c.y) for c in corners], dtype=np.float64),
                decoder="zxing",
                modules=17 + 4 * int(version) if version.isdigit() else None,
            )
        )
    return out, unread


def _payload_bytes(code: Any) -> bytes:  # noqa: ANN401 - a zxingcpp.Barcode
    """A zxing-cpp symbol's payload: its bytes, or its text as UTF-8 if they are not UTF-8.

    Kanji-mode segments (Japanese text) and ECI-declared charsets come as bytes in their own
    encoding (Shift_JIS, ...), which would be read as Latin-1 noise; zxing-cpp's text has
    decoded them, and ZBar and OpenCV return UTF-8 too.
    """
    raw = bytes(code.bytes)
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError:
        if code.content_type == _text_content():
            return str(code.text).encode("utf-8")
    return raw


def _text_content() -> object:
    import zxingcpp  # noqa: PLC0415

    return zxingcpp.ContentType.Text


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


LOCATED_CROP_SIZES: Final = 3.0
"""The third pass crops this many unread outline sizes around each unread symbol's centre."""
LOCATED_GROUP_SIZES: Final = 3.0
"""Unread symbols closer than this many outline sizes share one crop."""
MASK_GROWTH: Final = 1.15
"""A code found is painted out over its outline scaled by this about its centre (quiet zone)."""
MIN_CROP_PX: Final = 16
"""A crop narrower than this (px) around unread symbols is not read."""
MIN_SQUASH: Final = 1.15
MAX_SQUASH: Final = 2.5
"""An unread outline longer than ``MIN_SQUASH`` times its width has its crop squashed by
that ratio along its longer axis, at most by ``MAX_SQUASH``; rounder ones are read as they
are."""


def _inside(point: npt.NDArray[np.float64], polygon_px: npt.NDArray[np.float64]) -> bool:
    contour = np.asarray(polygon_px, dtype=np.float32).reshape(-1, 1, 2)
    return cv2.pointPolygonTest(contour, (float(point[0]), float(point[1])), measureDist=False) >= 0


def _outline_size(outline: npt.NDArray[np.float64]) -> float:
    return float(np.ptp(outline, axis=0).max())


def _groups(outlines: list[npt.NDArray[np.float64]]) -> list[list[npt.NDArray[np.float64]]]:
    """Unread outlines grouped greedily: each joins the first group whose first is near."""
    groups: list[list[npt.NDArray[np.float64]]] = []
    for outline in outlines:
        centre = outline.mean(axis=0)
        for group in groups:
            reach = LOCATED_GROUP_SIZES * max(_outline_size(outline), _outline_size(group[0]))
            if np.hypot(*(group[0].mean(axis=0) - centre)) < reach:
                group.append(outline)
                break
        else:
            groups.append([outline])
    return groups


def _squash(group: list[npt.NDArray[np.float64]]) -> npt.NDArray[np.float64] | None:
    """The 2x2 map that makes the group's median-elongated outline square, or None if round.

    The outline's edges from its first corner span a parallelogram; its longer principal
    axis is shrunk to the shorter one (ratio at most :data:`MAX_SQUASH`), so the crop loses
    no resolution across the foreshortened axis. The map is symmetric positive definite:
    it never mirrors.
    """
    squashes = []
    for outline in group:
        edges = np.column_stack([outline[1] - outline[0], outline[3] - outline[0]])
        axes, spans, _ = np.linalg.svd(edges)
        ratio = spans[0] / spans[1] if spans[1] > 1e-9 else MAX_SQUASH
        squashes.append((min(float(ratio), MAX_SQUASH), axes))
    squashes.sort(key=lambda squash: squash[0])
    ratio, axes = squashes[len(squashes) // 2]
    if ratio < MIN_SQUASH:
        return None
    return np.asarray(axes @ np.diag([1.0 / ratio, 1.0]) @ axes.T, dtype=np.float64)


def _masked_crop(
    gray: npt.NDArray[np.uint8], group: list[npt.NDArray[np.float64]], codes: list[RawCode]
) -> tuple[npt.NDArray[np.uint8], tuple[int, int]] | None:
    """The frame around a group of unread outlines with ``codes`` painted out, and its origin.

    The crop reaches :data:`LOCATED_CROP_SIZES` outline sizes from each outline's centre;
    None when it is too small to hold a symbol.
    """
    height, width = gray.shape
    centres = np.array([o.mean(axis=0) for o in group])
    reach = LOCATED_CROP_SIZES * np.array([[_outline_size(o)] for o in group])
    u0, v0 = np.clip(np.floor((centres - reach).min(axis=0)), 0, None).astype(int).tolist()
    u1, v1 = np.ceil((centres + reach).max(axis=0)).astype(int).tolist()
    u1, v1 = min(u1, width), min(v1, height)
    if min(u1 - u0, v1 - v0) < MIN_CROP_PX:
        return None
    crop = gray[v0:v1, u0:u1].copy()
    for code in codes:
        centre = code.polygon_px.mean(axis=0)
        grown = centre + MASK_GROWTH * (code.polygon_px - centre) - (u0, v0)
        cv2.fillConvexPoly(crop, np.round(grown).astype(np.int32), 255)
    return crop, (u0, v0)


def _squashed(
    crop: npt.NDArray[np.uint8], squash: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float64]]:
    """``crop`` mapped by the 2x2 ``squash`` (bilinear), and the 2x3 map back to the crop."""
    h, w = crop.shape
    box = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float64) @ squash.T
    shift = -box.min(axis=0)
    size = np.ceil(box.max(axis=0) + shift).astype(int).tolist()
    to_read = np.hstack([squash, shift[:, None]])
    image = cv2.warpAffine(
        crop, to_read, (size[0], size[1]), flags=cv2.INTER_LINEAR, borderValue=255
    )
    back = np.linalg.inv(np.vstack([to_read, [0.0, 0.0, 1.0]]))[:2]
    return np.asarray(image, dtype=np.uint8), np.asarray(back, dtype=np.float64)


def decode_located(
    gray: npt.NDArray[np.uint8],
    codes: list[RawCode],
    unread: list[npt.NDArray[np.float64]],
) -> list[RawCode]:
    """Codes read around the ``unread`` symbols (outlines, pixels) that no code covers.

    ``codes`` are those already found. Each group of nearby unread symbols (:func:`_groups`)
    gets one crop with every code found so far painted out (:func:`_masked_crop`), squashed
    by :func:`_squash`, and read by zxing-cpp's local-average pass; the outlines of the
    codes it reads are mapped back to the frame's pixels. A group whose symbols all lie in
    a code an earlier group's crop read is skipped.
    """
    found = list(codes)
    out: list[RawCode] = []
    usable = [o for o in unread if len(o) and _outline_size(o) > 0]
    for group in _groups([o for o in usable if not _covered(o, found)]):
        if all(_covered(o, out) for o in group):
            continue
        cropped = _masked_crop(gray, group, found)
        if cropped is None:
            continue
        crop, origin = cropped
        squash = _squash(group)
        back = np.hstack([np.eye(2), np.zeros((2, 1))])
        if squash is not None:
            crop, back = _squashed(crop, squash)
        for code in _read_zxing(crop)[0]:
            polygon = code.polygon_px @ back[:, :2].T + back[:, 2] + origin
            mapped = code._replace(polygon_px=polygon)
            if not any(_same_code(c, mapped) for c in found):
                found.append(mapped)
                out.append(mapped)
    return out


def _covered(outline: npt.NDArray[np.float64], codes: list[RawCode]) -> bool:
    """Whether the centre of an unread outline lies inside one of ``codes``."""
    return any(_inside(outline.mean(axis=0), c.polygon_px) for c in codes)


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
    # a light-on-dark label shows no dark finder pattern: the inverted image is read where
    # the first pass read nothing
    inverted = [] if first else [decode_zxing(gray, inverted=True)]
    if decoder == "auto" and not unread:
        # every symbol the first pass located was read; the second binarizer then rarely
        # adds a code (docs/accuracy.md, "Decoders")
        return [first, *inverted]
    passes = [first, decode_zxing(gray, fixed_threshold=True)]
    passes.append(decode_located(gray, merge_codes(*passes), unread))
    passes.extend(inverted)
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
