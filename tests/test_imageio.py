"""tactile_studio.imageio: size caps before decoding, no grayscale, no transparency, RGB uint8 out."""

from __future__ import annotations

import ast
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

import tactile_studio.imageio as imageio
from tactile_studio.control.records import goal_from_file, read_image
from tactile_studio.errors import RecordingError
from tactile_studio.imageio import decode_image, read_header

NATIVE = (240, 320)


def rgb(seed=0, size=(24, 32)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (*size, 3), dtype=np.uint8)


def encode(ext: str, arr: np.ndarray, *params) -> bytes:
    ok, data = cv2.imencode(ext, arr, list(params))
    assert ok
    return data.tobytes()


def png_claiming(width: int, height: int, color_type: int = 2) -> bytes:
    """A valid-looking PNG whose header claims ``width`` x ``height`` around a body of a few bytes."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, color_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")


def jpeg_claiming(width: int, height: int, components: int = 3) -> bytes:
    """SOI, an APP0 segment, then a baseline SOF0 claiming ``width`` x ``height``, and nothing else."""
    app0 = b"\xff\xe0" + struct.pack(">H", 16) + b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00"
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 8 + 3 * components, 8, height, width, components)
    sof += b"".join(bytes([i + 1, 0x11, 0]) for i in range(components))
    return b"\xff\xd8" + app0 + sof + b"\xff\xd9"


@pytest.fixture
def no_decoding(monkeypatch):
    """Fail the test if OpenCV is asked to decode anything."""
    monkeypatch.setattr(imageio.cv2, "imdecode", lambda *a: pytest.fail("the image was decoded before it was refused"))


def test_rgb_formats_round_trip_as_rgb_uint8():
    image = rgb()
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    for ext in (".png", ".bmp", ".tiff"):
        out = decode_image(encode(ext, bgr), f"x{ext}")
        assert out.dtype == np.uint8 and out.shape == (24, 32, 3) and np.array_equal(out, image), ext
    lossless_webp = decode_image(encode(".webp", bgr, cv2.IMWRITE_WEBP_QUALITY, 101), "x.webp")
    assert np.array_equal(lossless_webp, image)
    data = encode(".jpg", bgr)
    expected = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.array_equal(decode_image(data, "x.jpg"), expected)  # lossy, so: what OpenCV decodes, in RGB
    sixteen = decode_image(encode(".png", bgr.astype(np.uint16) * 257), "deep.png")
    assert sixteen.dtype == np.uint8 and np.array_equal(sixteen, image)


def test_headers_give_the_size_without_decoding(no_decoding):
    bgr = rgb(size=(30, 50))
    assert read_header(encode(".png", bgr)) == imageio.ImageHeader("png", 50, 30, grayscale=False)
    jpeg = read_header(encode(".jpg", bgr))
    assert (jpeg.format, jpeg.width, jpeg.height, jpeg.grayscale) == ("jpeg", 50, 30, False)
    for ext, params in ((".bmp", ()), (".webp", ()), (".webp", (cv2.IMWRITE_WEBP_QUALITY, 101))):
        header = read_header(encode(ext, bgr, *params))
        assert (header.width, header.height) == (50, 30), (ext, params)
    rgba = np.dstack([bgr, np.full((30, 50), 255, np.uint8)])
    assert (read_header(encode(".webp", rgba)).width, read_header(encode(".webp", rgba)).height) == (50, 30)
    assert read_header(encode(".png", bgr[:, :, 0])).grayscale
    assert read_header(encode(".jpg", bgr[:, :, 0])).grayscale


def test_huge_images_are_refused_from_the_header_without_allocating(no_decoding, tmp_path):
    huge = png_claiming(20000, 20000)
    assert len(huge) < 200
    with pytest.raises(RecordingError, match=r"20000x20000 pixels \(400 MP\)"):
        decode_image(huge, "huge.png")
    with pytest.raises(RecordingError, match="20000x20000"):
        decode_image(jpeg_claiming(20000, 20000), "huge.jpg")
    path = tmp_path / "huge.png"
    path.write_bytes(huge)
    with pytest.raises(RecordingError, match="20000x20000"):
        read_image(path)  # control.episode's reader
    with pytest.raises(RecordingError, match="20000x20000"):
        goal_from_file(path, NATIVE)
    with pytest.raises(RecordingError, match="MP are refused"):
        decode_image(png_claiming(640, 480), "x.png", max_pixels=640 * 479)


def test_files_over_the_byte_cap_are_refused_before_they_are_read(tmp_path, monkeypatch):
    path = tmp_path / "big.png"
    path.write_bytes(encode(".png", rgb()))
    monkeypatch.setattr(Path, "read_bytes", lambda self: pytest.fail("the file was read before its size was checked"))
    with pytest.raises(RecordingError, match="MB are refused"):
        imageio.read_image(path, max_bytes=100)
    with pytest.raises(RecordingError, match="MB are refused"):
        decode_image(b"\x89PNG\r\n\x1a\n" + b"\x00" * 200, "big.png", max_bytes=100)


def test_grayscale_is_refused(no_decoding):
    gray = rgb()[:, :, 0]
    for ext in (".png", ".jpg"):
        with pytest.raises(RecordingError, match="gray.* is a grayscale image"):
            decode_image(encode(ext, gray), f"gray{ext}")
    with pytest.raises(RecordingError, match="grayscale"):
        decode_image(png_claiming(32, 24, color_type=4), "gray-alpha.png")  # gray + alpha
    with pytest.raises(RecordingError, match="grayscale"):
        decode_image(jpeg_claiming(32, 24, components=1), "gray.jpg")


def test_grayscale_formats_known_only_after_decoding_are_refused():
    gray = rgb()[:, :, 0]
    for ext in (".bmp", ".tiff"):
        with pytest.raises(RecordingError, match="grayscale"):
            decode_image(encode(ext, gray), f"gray{ext}")


def test_transparency_is_refused_and_opaque_alpha_dropped():
    bgr = cv2.cvtColor(rgb(), cv2.COLOR_RGB2BGR)
    clear = np.dstack([bgr, np.zeros((24, 32), np.uint8)])
    with pytest.raises(RecordingError, match="fully transparent"):
        decode_image(encode(".png", clear), "clear.png")
    patchy = np.dstack([bgr, np.full((24, 32), 255, np.uint8)])
    patchy[0, :5, 3] = 254  # barely see-through is still see-through
    with pytest.raises(RecordingError, match="5 transparent or partly transparent pixels of 768"):
        decode_image(encode(".png", patchy), "patchy.png")
    with pytest.raises(RecordingError, match="transparent"):
        decode_image(encode(".webp", patchy, cv2.IMWRITE_WEBP_QUALITY, 101), "patchy.webp")
    opaque = np.dstack([bgr, np.full((24, 32), 255, np.uint8)])
    assert np.array_equal(decode_image(encode(".png", opaque), "opaque.png"), rgb())
    deep = opaque.astype(np.uint16) * 257
    assert np.array_equal(decode_image(encode(".png", deep), "deep.png"), rgb())


def test_not_an_image_empty_and_truncated():
    with pytest.raises(RecordingError, match="empty"):
        decode_image(b"", "empty.png")
    with pytest.raises(RecordingError, match="notes.txt is not an image"):
        decode_image(b"hello, I am a text file", "notes.txt")
    good = encode(".png", rgb())
    with pytest.raises(RecordingError, match="cannot be decoded"):
        decode_image(good[:20], "cut.png")  # the header is cut
    with pytest.raises(RecordingError, match="cannot be decoded"):
        decode_image(good[: len(good) // 2], "half.png")  # the header is fine, the pixels are not
    with pytest.raises(RecordingError, match="cannot be decoded"):
        decode_image(b"\xff\xd8\xff\xe0\x00\x10JFIF", "cut.jpg")
    with pytest.raises(RecordingError, match="no such image file"):
        imageio.read_image(Path("/nonexistent/goal.png"))


def test_goal_from_file_uses_the_validated_reader(tmp_path):
    gray = tmp_path / "gray.png"
    cv2.imwrite(str(gray), rgb(size=NATIVE)[:, :, 0])
    with pytest.raises(RecordingError, match="grayscale"):
        goal_from_file(gray, NATIVE)
    clear = tmp_path / "clear.png"
    cv2.imwrite(str(clear), np.zeros((*NATIVE, 4), np.uint8))
    with pytest.raises(RecordingError, match="fully transparent"):
        goal_from_file(clear, NATIVE)
    ok = tmp_path / "ok.png"
    cv2.imwrite(str(ok), cv2.cvtColor(rgb(size=NATIVE), cv2.COLOR_RGB2BGR))
    image, warning = goal_from_file(ok, NATIVE)
    assert warning is None and np.array_equal(image, rgb(size=NATIVE))


def test_imageio_is_a_leaf():
    tree = ast.parse(Path(imageio.__file__).read_text())
    ours = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module
            and n.module.startswith("tactile_studio")}
    ours |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
             if a.name.startswith("tactile_studio")}
    assert ours <= {"tactile_studio.errors", "tactile_studio.fileio"}, ours
