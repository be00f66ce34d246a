"""Image files in and out: RGB ``uint8 (H, W, 3)`` on our side, PNG and friends on disk.

A leaf module like ``fileio.py`` (it imports only ``errors`` and ``fileio``). Everything outside
it (and the webcam driver, ``rig/camera.py``) holds RGB; the conversion to and from OpenCV's BGR
happens here only.

Writing: :func:`encode_png` (RGB in, PNG bytes out) and :func:`write_png`, which writes
atomically (a temporary file in the same folder, fsync, rename: :func:`fileio.atomic_write_bytes`),
so a crash or a failed encode leaves the old file, never half a new one.

Reading (:func:`read_image`, :func:`decode_image`, used by the goals and by
``control.episode.read_image``): a file or an upload becomes RGB or a clear error, and
nothing is decoded before the cheap checks pass:

1. the size in bytes (``max_bytes``), before a file is even read;
2. the pixel dimensions, read from the header (PNG ``IHDR``, JPEG ``SOF``, BMP, WebP), against
   ``max_pixels``: a 20000x20000 PNG of a few hundred bytes is refused without allocating
   its 1.2 GB of pixels; TIFF, whose header we do not parse, is decoded by OpenCV under the
   byte cap and its size checked afterwards;
3. grayscale (PNG colour types 0 and 4, one-component JPEG; a one-channel decode of the
   other formats) is **refused**, not converted: a tactile frame is colour, and a gray goal
   would be one the sensor can never show, so the controller would chase it forever.

After decoding: an alpha channel with any transparent or partly transparent pixel is
refused (a tactile frame has no transparency, and what shows through would be a guess); an
opaque alpha channel is dropped; 16-bit samples are scaled to 8 bits. BMP alpha is dropped
unread: 32-bit BMP writers often leave it zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from tactile_studio.errors import RecordingError
from tactile_studio.fileio import atomic_write_bytes

MAX_FILE_BYTES = 64 * 1024 * 1024  # a 16 MP PNG is at most ~50 MB
MAX_PIXELS = 4096 * 4096  # 16.7 MP: phone photos fit; decoding one takes ~70 MB
FORMATS = "PNG, JPEG, BMP, WebP or TIFF"

_PNG = b"\x89PNG\r\n\x1a\n"
_PNG_GRAY_TYPES = (0, 4)  # gray, gray + alpha (2: RGB, 3: palette, 6: RGBA)
# JPEG start-of-frame markers carry the size: C0-CF except DHT (C4), JPG (C8) and DAC (CC)
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


@dataclass(frozen=True)
class ImageHeader:
    """What the first bytes of an image file say, before any pixel is decoded."""

    format: str  # png | jpeg | bmp | webp | tiff
    width: int | None = None  # None: this format's header is not parsed (TIFF)
    height: int | None = None
    grayscale: bool | None = None  # None: not known until decoded


def sniff_format(data: bytes) -> str | None:
    """The image format from the file signature, or None when it is no image we read."""
    if data.startswith(_PNG):
        return "png"
    if data.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if data.startswith(b"BM"):
        return "bmp"
    if data.startswith(b"RIFF") and data[8:12] == b"WEBP":
        return "webp"
    if data.startswith((b"II*\x00", b"MM\x00*")):
        return "tiff"
    return None


def _u16be(b: bytes, i: int) -> int:
    return int.from_bytes(b[i:i + 2], "big")


def _u32be(b: bytes, i: int) -> int:
    return int.from_bytes(b[i:i + 4], "big")


def _png_header(data: bytes, name: str) -> ImageHeader:
    # signature (8) + the first chunk, which must be IHDR: length 13, "IHDR", width, height, depth, colour type
    if len(data) < 26 or _u32be(data, 8) != 13 or data[12:16] != b"IHDR":
        raise RecordingError(f"{name} looks like a PNG but cannot be decoded (no IHDR header: truncated or corrupt?)")
    return ImageHeader("png", _u32be(data, 16), _u32be(data, 20), grayscale=data[25] in _PNG_GRAY_TYPES)


def _jpeg_header(data: bytes, name: str) -> ImageHeader:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            break
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            break
        length = _u16be(data, i + 2)
        if length < 2:
            break
        if marker in _SOF_MARKERS:
            if i + 10 > n:
                break
            # precision (1), height (2), width (2), components (1)
            height, width, components = _u16be(data, i + 5), _u16be(data, i + 7), data[i + 9]
            if height == 0:  # the height comes later (DNL): not a frame a camera writes
                raise RecordingError(f"{name}: a JPEG without its height in the frame header is not supported")
            return ImageHeader("jpeg", width, height, grayscale=components == 1)
        i += 2 + length
    raise RecordingError(f"{name} looks like a JPEG but cannot be decoded (no frame header: truncated or corrupt?)")


def _bmp_header(data: bytes, name: str) -> ImageHeader:
    if len(data) < 26:
        raise RecordingError(f"{name} looks like a BMP but cannot be decoded (truncated header)")
    dib = int.from_bytes(data[14:18], "little")
    if dib == 12:  # OS/2 BITMAPCOREHEADER: 16-bit unsigned sizes
        return ImageHeader("bmp", int.from_bytes(data[18:20], "little"), int.from_bytes(data[20:22], "little"))
    width = int.from_bytes(data[18:22], "little", signed=True)
    height = int.from_bytes(data[22:26], "little", signed=True)  # negative: stored top-down
    return ImageHeader("bmp", abs(width), abs(height))


def _webp_header(data: bytes, name: str) -> ImageHeader:
    chunk = data[12:16]
    if chunk == b"VP8X" and len(data) >= 30:  # extended: 24-bit canvas width-1, height-1
        w = int.from_bytes(data[24:27], "little") + 1
        h = int.from_bytes(data[27:30], "little") + 1
        return ImageHeader("webp", w, h, grayscale=False)
    if chunk == b"VP8L" and len(data) >= 25 and data[20] == 0x2F:  # lossless: 14-bit width-1, height-1
        bits = int.from_bytes(data[21:25], "little")
        return ImageHeader("webp", (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1, grayscale=False)
    if chunk == b"VP8 " and len(data) >= 30 and data[23:26] == b"\x9d\x01\x2a":  # lossy key frame
        w = int.from_bytes(data[26:28], "little") & 0x3FFF
        h = int.from_bytes(data[28:30], "little") & 0x3FFF
        return ImageHeader("webp", w, h, grayscale=False)
    raise RecordingError(f"{name} looks like a WebP but cannot be decoded (unknown or truncated header)")


def read_header(data: bytes, name: str = "image") -> ImageHeader:
    """Format, pixel size and colour kind from an image's first bytes (nothing is decoded).

    Raises:
        RecordingError: not an image we read, or a header that is truncated or malformed.
    """
    fmt = sniff_format(data)
    if fmt is None:
        raise RecordingError(f"{name} is not an image (expected {FORMATS})")
    if fmt == "png":
        return _png_header(data, name)
    if fmt == "jpeg":
        return _jpeg_header(data, name)
    if fmt == "bmp":
        return _bmp_header(data, name)
    if fmt == "webp":
        return _webp_header(data, name)
    return ImageHeader("tiff")


def _check_pixels(width: int, height: int, name: str, max_pixels: int) -> None:
    if width <= 0 or height <= 0:
        raise RecordingError(f"{name}: an image of {width}x{height} pixels is empty")
    if width * height > max_pixels:
        raise RecordingError(f"{name} is {width}x{height} pixels ({width * height / 1e6:.0f} MP); images over "
                             f"{max_pixels / 1e6:.1f} MP are refused: scale it down first")


def _grayscale_error(name: str) -> RecordingError:
    return RecordingError(f"{name} is a grayscale image; a goal must be a colour tactile frame (RGB) like the "
                          "sensor's: capture it with the sensor, or save it in colour")


def _to_uint8(arr: np.ndarray, name: str) -> np.ndarray:
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype == np.uint16:
        return ((arr.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
    raise RecordingError(f"{name}: {arr.dtype} samples are not supported (expected 8- or 16-bit)")


def _drop_opaque_alpha(arr: np.ndarray, name: str) -> np.ndarray:
    """(H, W, 4) uint8 -> (H, W, 3), or RecordingError when any pixel is not fully opaque."""
    alpha = arr[:, :, 3]
    if alpha.min() < 255:
        if alpha.max() == 0:
            raise RecordingError(f"{name} is fully transparent (every alpha value is 0); a tactile frame has no "
                                 "transparency: save it without an alpha channel")
        clear = int(np.count_nonzero(alpha < 255))
        raise RecordingError(f"{name} has {clear} transparent or partly transparent pixels of {alpha.size}; a "
                             "tactile frame has no transparency: flatten it, or save it without an alpha channel")
    return arr[:, :, :3]


def decode_image(data: bytes, name: str = "image", *, max_bytes: int = MAX_FILE_BYTES,
                 max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Validate and decode an image held in memory (an upload, a file's bytes).

    Args:
        data: the encoded file.
        name: how errors name it (a file name or path).
        max_bytes: refuse larger files.
        max_pixels: refuse images with more pixels (checked from the header before decoding).

    Returns:
        RGB ``uint8 (H, W, 3)``.

    Raises:
        RecordingError: empty, too large, not an image, grayscale, transparent, or undecodable;
            the message says which and names ``name``.
    """
    if not data:
        raise RecordingError(f"{name} is empty")
    if len(data) > max_bytes:
        raise RecordingError(f"{name} is {len(data) / 2**20:.1f} MB; image files over "
                             f"{max_bytes / 2**20:.0f} MB are refused")
    header = read_header(data, name)
    if header.width is not None and header.height is not None:
        _check_pixels(header.width, header.height, name, max_pixels)
    if header.grayscale:
        raise _grayscale_error(name)
    # JPEG has no alpha, and IMREAD_COLOR applies its EXIF orientation; the others keep alpha and 16 bits
    flag = cv2.IMREAD_COLOR if header.format == "jpeg" else cv2.IMREAD_UNCHANGED
    arr = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if arr is None or arr.size == 0:
        raise RecordingError(f"{name} looks like a {header.format.upper()} but cannot be decoded "
                             "(truncated or corrupt?)")
    _check_pixels(arr.shape[1], arr.shape[0], name, max_pixels)  # formats without a parsed header
    if arr.ndim == 2 or arr.shape[2] in (1, 2):
        raise _grayscale_error(name)
    arr = _to_uint8(arr, name)
    if arr.shape[2] == 4:
        arr = arr[:, :, :3] if header.format == "bmp" else _drop_opaque_alpha(arr, name)
    return np.ascontiguousarray(cv2.cvtColor(arr, cv2.COLOR_BGR2RGB))


def read_image(path: Path, *, max_bytes: int = MAX_FILE_BYTES, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """An image file as RGB ``uint8 (H, W, 3)``, checked as :func:`decode_image` does.

    The size in bytes is checked before the file is read.

    Raises:
        RecordingError: missing, unreadable, or refused by :func:`decode_image`.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if not path.is_file():
            raise RecordingError(f"{path} is not a file")
        if size > max_bytes:
            raise RecordingError(f"{path} is {size / 2**20:.1f} MB; image files over "
                                 f"{max_bytes / 2**20:.0f} MB are refused")
        data = path.read_bytes()
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such image file") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    return decode_image(data, str(path), max_bytes=max_bytes, max_pixels=max_pixels)


def encode_png(rgb: np.ndarray, name: str = "image") -> bytes:
    """An RGB image as PNG bytes.

    Args:
        rgb: ``uint8 (H, W, 3)``, RGB (converted to OpenCV's BGR here).
        name: how errors name it (a file name or path).

    Raises:
        RecordingError: (a ValueError) not ``uint8``, not ``(H, W, 3)``, empty, or not encodable.
    """
    arr = np.asarray(rgb)
    if arr.dtype != np.uint8:
        raise RecordingError(f"{name}: a PNG is written from uint8 samples (0-255), got {arr.dtype}; "
                             "scale and convert it first (floats in [0, 1]: (x * 255).round().astype(np.uint8))")
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise RecordingError(f"{name}: expected an RGB image of shape (H, W, 3), got shape {arr.shape}")
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RecordingError(f"{name}: OpenCV could not encode a {arr.shape[1]}x{arr.shape[0]} PNG")
    return buf.tobytes()


def write_png(path: Path, rgb: np.ndarray) -> Path:
    """Write an RGB ``uint8 (H, W, 3)`` image to ``path`` as PNG, atomically.

    The image is encoded before anything touches the disk; then a temporary file beside
    ``path`` is written, fsynced and renamed over it. Whatever fails (the encode, a full
    disk, a kill), an existing file at ``path`` stays as it was and no temporary file is left.
    The folder is created if missing.

    Returns:
        ``path``.

    Raises:
        RecordingError: the image is not RGB uint8 (:func:`encode_png`).
        OSError: the file cannot be written.
    """
    path = Path(path)
    data = encode_png(rgb, str(path))
    atomic_write_bytes(path, lambda f: f.write(data))
    return path
