"""Image header probe (no decoding), truncation checks, reduced decoding; on written and on real files."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from handdata.io.errors import HanddataError
from handdata.io.media import decode, probe, probe_file, read_image


def _jpeg(w=64, h=48, progressive=False, channels=3) -> bytes:
    image = np.random.default_rng(0).integers(0, 255, (h, w, channels) if channels > 1 else (h, w), np.uint8)
    params = [cv2.IMWRITE_JPEG_QUALITY, 90] + ([cv2.IMWRITE_JPEG_PROGRESSIVE, 1] if progressive else [])
    return cv2.imencode(".jpg", image, params)[1].tobytes()


@pytest.mark.parametrize("progressive", [False, True])
def test_jpeg_size_from_header(progressive):
    info = probe(_jpeg(64, 48, progressive), "x.jpg")
    assert (info.format, info.width, info.height, info.channels) == ("jpeg", 64, 48, 3)


def test_grey_jpeg_and_png():
    assert probe(_jpeg(30, 20, channels=1), "g.jpg").channels == 1
    png = cv2.imencode(".png", np.zeros((7, 9, 4), np.uint8))[1].tobytes()
    info = probe(png, "a.png")
    assert (info.format, info.width, info.height, info.channels) == ("png", 9, 7, 4)


def test_truncated_and_foreign_files_are_named():
    data = _jpeg()
    with pytest.raises(HanddataError, match="x.jpg: truncated JPEG"):
        probe(data[: len(data) // 2], "x.jpg")
    with pytest.raises(HanddataError, match="x.jpg: truncated or corrupt JPEG header"):
        probe(data[:20], "x.jpg")
    png = cv2.imencode(".png", np.zeros((7, 9), np.uint8))[1].tobytes()
    with pytest.raises(HanddataError, match="truncated PNG"):
        probe(png[:-5], "a.png")
    with pytest.raises(HanddataError, match="not a JPEG or PNG"):
        probe(b"GIF89a....", "a.gif")
    with pytest.raises(HanddataError, match="empty"):
        probe(b"", "e.jpg")


def test_probe_file_reads_header_and_tail_only(tmp_path):
    # An APP segment larger than the first read puts the SOF beyond it: the probe must still find it.
    data = _jpeg(80, 60)
    big_app = b"\xff\xe1" + (65000).to_bytes(2, "big") + b"\0" * 64998
    padded = data[:2] + big_app + big_app + data[2:]
    path = tmp_path / "big.jpg"
    path.write_bytes(padded)
    assert (probe_file(path).width, probe_file(path).height) == (80, 60)
    path.write_bytes(data[:-100])
    with pytest.raises(HanddataError, match="truncated JPEG"):
        probe_file(path)
    with pytest.raises(HanddataError, match="missing image"):
        probe_file(tmp_path / "nope.jpg")


def test_reduced_decode():
    data = _jpeg(640, 480)
    assert decode(data).shape == (480, 640, 3)
    assert decode(data, reduce=8).shape == (60, 80, 3)
    assert decode(data, reduce=4, color=False).shape == (120, 160)


def test_real_detector_images(real_dir):
    """The Hands23 demo images: real EPIC-KITCHENS, COCO and video frames."""
    paths = sorted((real_dir / "hands23_demo" / "images").glob("*.jpg"))
    assert len(paths) == 5
    sizes = set()
    for path in paths:
        data, info = read_image(path)
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        assert (info.width, info.height) == (decoded.shape[1], decoded.shape[0]), path.name
        assert probe_file(path) == info
        sizes.add((info.width, info.height))
    assert {(1920, 1080), (640, 480), (1280, 720)} <= sizes


def test_real_detector_masks_are_pngs(real_dir):
    for path in sorted((real_dir / "hands23_demo" / "result" / "masks").glob("*.png"))[:4]:
        info = probe_file(path)
        decoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert info.format == "png" and (info.height, info.width) == decoded.shape[:2]


def _with_exif_thumbnail(main: bytes, thumbnail: bytes) -> bytes:
    """A camera-style JPEG: SOI, an APP1 Exif segment holding a TIFF header and a whole thumbnail JPEG (with its
    own SOF, which a naive scan for FFC0 would take for the image's), then the main image's segments."""
    import struct

    tiff = b"II*\x00" + struct.pack("<I", 8) + struct.pack("<H", 0) + struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + tiff + thumbnail
    return main[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + main[2:]


def test_a_camera_jpeg_with_an_exif_thumbnail_gives_the_main_size():
    data = _with_exif_thumbnail(_jpeg(640, 480), _jpeg(160, 120))
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (480, 640, 3)  # a valid file
    info = probe(data, "camera.jpg")
    assert (info.width, info.height) == (640, 480)


@settings(max_examples=300, deadline=None)
@given(data=st.data(), kind=st.sampled_from(["jpeg", "progressive", "png", "exif"]))
def test_the_header_reader_never_fails_on_damaged_headers(data, kind):
    """Truncated or mutated headers: probe gives a size within bounds or a HanddataError, nothing else."""
    from handdata.io.media import MAX_PIXELS

    original = {"jpeg": lambda: _jpeg(64, 48), "progressive": lambda: _jpeg(64, 48, True),
                "png": lambda: cv2.imencode(".png", np.zeros((7, 9, 3), np.uint8))[1].tobytes(),
                "exif": lambda: _with_exif_thumbnail(_jpeg(64, 48), _jpeg(16, 12))}[kind]()
    damaged = bytearray(original[: data.draw(st.integers(0, min(len(original), 700)))]) \
        if data.draw(st.booleans()) else bytearray(original)
    for _ in range(data.draw(st.integers(0, 6))):
        if damaged:
            damaged[data.draw(st.integers(0, min(len(damaged), 400) - 1))] = data.draw(st.integers(0, 255))
    try:
        info = probe(bytes(damaged), "damaged")
    except HanddataError as exc:
        assert str(exc).startswith("damaged: ")
        return
    assert 0 < info.width * info.height <= MAX_PIXELS


def test_a_header_claiming_a_huge_image_is_refused():
    import struct

    png = bytearray(cv2.imencode(".png", np.zeros((7, 9, 3), np.uint8))[1].tobytes())
    struct.pack_into(">II", png, 16, 100_000, 100_000)
    with pytest.raises(HanddataError, match="claims 100000x100000 pixels"):
        probe(bytes(png), "huge.png")
