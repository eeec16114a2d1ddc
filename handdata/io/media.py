"""Image bytes: JPEG/PNG header probe (size without decoding), truncation check, passthrough, decoding.

Image bytes are stored as the source wrote them; nothing here re-encodes a source image. The probe reads the
JPEG SOF segment or the PNG IHDR chunk for the size and checks the end marker (JPEG EOI, PNG IEND), which
is how a truncated file is caught without decoding it.
"""

from __future__ import annotations

import os
import struct
import tempfile
import zipfile
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from handdata.io import provenance
from handdata.io.errors import HanddataError
from handdata.io.paths import open_regular, stat_regular

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}
# Start-of-frame markers (baseline, progressive, lossless, arithmetic); C4 DHT, C8 JPG and CC DAC are not SOFs.
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
MAX_PIXELS = 1 << 27  # 134 Mpx: larger is a damaged or hostile header (ARCTIC's largest frames are 5.6 Mpx)
MAX_IMAGE_BYTES = 256 << 20  # a zip member declaring more than this is not a frame (a zip bomb, or damage)
_HEADER_READ = 1 << 16  # bytes read for a header from disk (--images reference)
_HEADER_WINDOW = 1 << 12  # bytes first copied for a header from memory


@dataclass(frozen=True)
class ImageInfo:
    format: str  # "jpeg" or "png"
    width: int
    height: int
    channels: int


def probe(data: bytes, where: str | Path, check_end: bool = True) -> ImageInfo:
    """Format and size of an encoded image; HanddataError(where, ...) when it is not a whole JPEG or PNG, or
    when its header claims more than MAX_PIXELS (nothing is decoded before this check)."""
    if data.startswith(b"\xff\xd8"):
        info = _probe_jpeg(data, where)
        if check_end and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
            raise HanddataError(where, None, "truncated JPEG (no end-of-image marker)")
        return _bounded(info, where)
    if data.startswith(_PNG_SIGNATURE):
        info = _probe_png(data, where)
        if check_end and not data.endswith(_PNG_IEND):
            raise HanddataError(where, None, "truncated PNG (no IEND chunk)")
        return _bounded(info, where)
    if not data:
        raise HanddataError(where, None, "empty image file")
    raise HanddataError(where, None, "not a JPEG or PNG file")


def _bounded(info: ImageInfo, where: str | Path) -> ImageInfo:
    if info.width * info.height > MAX_PIXELS:
        raise HanddataError(where, None, f"image header claims {info.width}x{info.height} pixels, more than "
                            f"{MAX_PIXELS} (a damaged header?)")
    return info


def _probe_jpeg(data: bytes, where: str | Path) -> ImageInfo:
    pos, end = 2, len(data)
    while pos + 4 <= end:
        if data[pos] != 0xFF:
            raise HanddataError(where, None, f"corrupt JPEG header (no marker at byte {pos})")
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            pos += 2
            continue
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if marker in _JPEG_SOF:
            if pos + 10 > end:
                break
            height, width = struct.unpack_from(">HH", data, pos + 5)
            channels = data[pos + 9]
            if width == 0 or height == 0:
                raise HanddataError(where, None, f"JPEG header gives size {width}x{height}")
            return ImageInfo("jpeg", width, height, channels)
        if marker in (0xDA, 0xD9):  # start of scan or end of image before any SOF
            break
        pos += 2 + length
    raise HanddataError(where, None, "truncated or corrupt JPEG header (no frame size)")


def _probe_png(data: bytes, where: str | Path) -> ImageInfo:
    if len(data) < 29 or data[12:16] != b"IHDR":
        raise HanddataError(where, None, "truncated or corrupt PNG header (no IHDR)")
    width, height = struct.unpack_from(">II", data, 16)
    if width == 0 or height == 0:
        raise HanddataError(where, None, f"PNG header gives size {width}x{height}")
    color_type = data[25]
    return ImageInfo("png", width, height, _PNG_CHANNELS.get(color_type, 3))


def probe_file(path: str | Path) -> ImageInfo:
    """Probe a file reading only its header and last bytes (for --images reference)."""
    try:
        with open_regular(path) as f:
            head = f.read(_HEADER_READ)
            size = os.fstat(f.fileno()).st_size
            f.seek(max(size - 64, 0))
            tail = f.read()
    except FileNotFoundError:
        raise HanddataError(path, None, "missing image") from None
    except OSError as exc:
        raise HanddataError(path, None, f"cannot read image ({exc.strerror})") from None
    try:
        info = probe(head, path, check_end=False)
    except HanddataError:
        if len(head) < size:  # a header longer than the first read: read it all
            with open_regular(path) as f:
                return probe(f.read(), path)
        raise
    if not _has_end_marker(info.format, tail):
        raise HanddataError(path, None, f"truncated {info.format.upper()} (no end marker)")
    return info


def read_image(path: str | Path) -> tuple[bytes, ImageInfo]:
    """The file's bytes, verbatim, and its probed header."""
    try:
        with open_regular(path) as f:
            data = f.read()
    except FileNotFoundError:
        raise HanddataError(path, None, "missing image") from None
    except OSError as exc:
        raise HanddataError(path, None, f"cannot read image ({exc.strerror})") from None
    return data, probe(data, path)


IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


@dataclass
class LoadedImages:
    """The `image` column for the files that loaded, in request order, and what happened to the others."""

    column: pa.StructArray
    infos: list[ImageInfo]  # one per loaded file
    ok: np.ndarray  # (requested,) bool: loaded
    errors: list[HanddataError]


def load_images(files: list[tuple[Path, str]], mode: str, sizes: list[int] | None = None) -> LoadedImages:
    """Read (absolute path, path relative to the dataset root) files into an `image` column.

    embed: each file is read once, straight into the buffer that becomes the Arrow binary column (one copy of
    the bytes, no re-encoding), sized by `sizes` (the caller's stat of each file, 0 where it had none; stat here
    when not given) and checked against the open file's own fstat (its provenance stat too: one path lookup to
    open it, no second stat); reference: only headers and ends are read, bytes are null. A missing, short or
    truncated file is an error for that item, not for the batch. `mode`: "embed" or "reference" (a
    handdata.core.options.ImageMode is its value).
    """
    ok = np.zeros(len(files), dtype=bool)
    infos, errors, rels = [], [], []
    if mode == "reference":
        for i, (path, rel) in enumerate(files):
            try:
                infos.append(probe_file(path))
            except HanddataError as exc:
                errors.append(exc)
                continue
            provenance.note(path, kind="image")  # headers read: size and mtime
            ok[i] = True
            rels.append(rel)
        data = pa.nulls(len(rels), pa.binary())
    else:
        if sizes is None:
            sizes = []
            for path, _ in files:
                try:
                    sizes.append(os.stat(path).st_size)
                except OSError:
                    sizes.append(0)
        buffer = np.empty(max(sum(sizes), 1), dtype=np.uint8)  # a file's bytes land where its size says
        offsets = [0]
        for i, ((path, rel), size) in enumerate(zip(files, sizes)):
            start = offsets[-1]
            try:  # one open (confined to ROOT, a link out refused), its fstat: a regular file, and the size
                with open_regular(path) as f:
                    st = os.fstat(f.fileno())
                    if st.st_size != size or f.readinto(memoryview(buffer)[start : start + size]) != size:
                        raise HanddataError(path, None, "file changed size while being read")
                view = memoryview(buffer)[start : start + size]
                provenance.note(path, kind="image", stat=st, embedded=True)  # the row holds these bytes: not hashed
                info = probe_buffer(view, path)
            except HanddataError as exc:
                errors.append(exc)
                continue
            except FileNotFoundError:
                errors.append(HanddataError(path, None, "missing image"))
                continue
            except OSError as exc:
                errors.append(HanddataError(path, None, f"cannot read image ({exc.strerror})"))
                continue
            ok[i] = True
            infos.append(info)
            rels.append(rel)
            offsets.append(start + size)
        if offsets[-1] >= 1 << 31:
            raise ValueError("a batch of images over 2 GiB: use smaller batches (binary offsets are int32)")
        data = pa.Array.from_buffers(pa.binary(), len(rels), [None, pa.py_buffer(np.array(offsets, np.int32)),
                                                              pa.py_buffer(buffer[: offsets[-1]])])
    column = pa.StructArray.from_arrays([data, pa.array(rels, pa.string())], fields=list(IMAGE_TYPE))
    return LoadedImages(column, infos, ok, errors)


def images_from_bytes(items: list[tuple[bytes | None, str, str]]) -> LoadedImages:
    """An `image` column from in-memory files: (bytes or None when missing, path relative to the root, where
    to name it in errors). For sources that are not files of their own (zip members, decoded video frames)."""
    ok = np.zeros(len(items), dtype=bool)
    infos, errors, datas, rels = [], [], [], []
    for i, (data, rel, where) in enumerate(items):
        try:
            if data is None:
                raise HanddataError(where, None, "missing image")
            info = probe_buffer(memoryview(data), where)
        except HanddataError as exc:
            errors.append(exc)
            continue
        ok[i] = True
        infos.append(info)
        datas.append(data)
        rels.append(rel)
    column = pa.StructArray.from_arrays([pa.array(datas, pa.binary()), pa.array(rels, pa.string())],
                                        fields=list(IMAGE_TYPE))
    return LoadedImages(column, infos, ok, errors)


def probe_buffer(view: memoryview, path: Path) -> ImageInfo:
    """probe() on a whole file in memory, copying only a small header window and the last bytes."""
    info = None
    for window in (_HEADER_WINDOW, _HEADER_READ, len(view)):  # the size is almost always in the first 4 KB
        try:
            info = probe(bytes(view[:window]), path, check_end=False)
            break
        except HanddataError:
            if window >= len(view):
                raise
    if not _has_end_marker(info.format, bytes(view[-64:])):
        raise HanddataError(path, None, f"truncated {info.format.upper()} (no end marker)")
    return info


def _has_end_marker(fmt: str, tail: bytes) -> bool:
    return tail.rstrip(b"\x00").endswith(b"\xff\xd9") if fmt == "jpeg" else tail.endswith(_PNG_IEND)


class ZipArchive:
    """The members of one zip by base name (VISOR ships a video's frames flat in PXX_YY.zip), or with
    `by_path` by their path inside the zip (ARCTIC's <seq>.zip holds <view>/<n>.jpg; a single top folder that
    every member shares is left out of the key), read without unpacking. A member is read only after its declared
    size is checked, and any damage (a truncated archive, a bad CRC, a bad deflate stream) is a HanddataError
    naming the zip and the member."""

    def __init__(self, path: str | Path, by_path: bool = False):
        self.path = Path(path)
        try:
            self._file = open_regular(self.path)
        except OSError as exc:
            raise HanddataError(self.path, None, f"unreadable zip ({exc})") from None
        try:
            self._zip = zipfile.ZipFile(self._file)
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
            self._file.close()
            raise HanddataError(self.path, None, f"unreadable zip ({exc})") from None
        provenance.note(self.path)  # members are read, not the whole file: size and mtime
        files = [info for info in self._zip.infolist() if not info.is_dir()]
        if not by_path:
            self._members = {Path(info.filename).name: info for info in files}
            return
        parts = [Path(info.filename).parts for info in files]
        tops = {p[0] for p in parts if len(p) > 1}
        strip = 1 if len(tops) == 1 and all(len(p) > 2 for p in parts) else 0
        self._members = {"/".join(p[strip:]): info for p, info in zip(parts, files)}

    def names(self) -> set[str]:
        return set(self._members)

    def size(self, name: str) -> int:
        info = self._members.get(name)
        return info.file_size if info else 0

    def read(self, name: str) -> bytes:
        info = self._members.get(name)
        if info is None:
            raise HanddataError(self.path, name, "missing zip member")
        if info.file_size > MAX_IMAGE_BYTES:
            raise HanddataError(self.path, name, f"zip member declares {info.file_size} bytes, more than an image "
                                f"can be ({MAX_IMAGE_BYTES})")
        if info.flag_bits & 0x1:  # zipfile would ask for a password (RuntimeError)
            raise HanddataError(self.path, name, "encrypted zip member (password-protected): not readable")
        try:
            with self._zip.open(info) as member:
                data = member.read(MAX_IMAGE_BYTES + 1)
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error, NotImplementedError) as exc:
            raise HanddataError(self.path, name, f"unreadable zip member ({exc})") from None
        if len(data) > MAX_IMAGE_BYTES:
            raise HanddataError(self.path, name, "zip member inflates past its declared size")
        return data

    def close(self) -> None:
        self._zip.close()
        self._file.close()


def encode_jpeg(image: np.ndarray, quality: int = 95) -> bytes:
    """Encode a decoded frame (BGR) once, as JPEG: for sources whose images are not files (video frames)."""
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"OpenCV could not encode a {image.shape} frame as JPEG")
    return data.tobytes()


def decode(data: bytes, reduce: int = 1, color: bool = True) -> np.ndarray | None:
    """Decode to a BGR (or grey) uint8 array, at 1/reduce of the size (reduce in 1, 2, 4, 8); JPEGs are decoded
    at the reduced scale directly (libjpeg DCT scaling), which is several times faster than a full decode."""
    flags = {
        (1, True): cv2.IMREAD_COLOR,
        (2, True): cv2.IMREAD_REDUCED_COLOR_2,
        (4, True): cv2.IMREAD_REDUCED_COLOR_4,
        (8, True): cv2.IMREAD_REDUCED_COLOR_8,
        (1, False): cv2.IMREAD_GRAYSCALE,
        (2, False): cv2.IMREAD_REDUCED_GRAYSCALE_2,
        (4, False): cv2.IMREAD_REDUCED_GRAYSCALE_4,
        (8, False): cv2.IMREAD_REDUCED_GRAYSCALE_8,
    }
    if (reduce, color) not in flags:
        raise ValueError(f"reduce must be 1, 2, 4 or 8, got {reduce}")
    return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags[(reduce, color)])


@contextmanager
def _captured_stderr():
    """What C libraries write to file descriptor 2 meanwhile (libjpeg reports corrupt scan data only as a
    warning there; OpenCV then returns the image anyway). A file, not a pipe: a long report cannot block."""
    sink = tempfile.TemporaryFile()
    saved = os.dup(2)
    os.dup2(sink.fileno(), 2)
    lines: list[str] = []
    try:
        yield lines
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        sink.seek(0)
        lines.extend(sink.read().decode("utf-8", "replace").splitlines())
        sink.close()


def decode_strict(data: bytes, where: str | Path, reduce: int = 1) -> np.ndarray:
    """decode(), but any warning the decoder prints (corrupt JPEG data, a premature end, a bad PNG chunk) is an
    error: HanddataError naming `where` and the decoder's first line."""
    info = probe(data, where)
    with _captured_stderr() as messages:
        pixels = decode(data, reduce=reduce if info.format == "jpeg" else 1, color=False)
    if pixels is None:
        raise HanddataError(where, None, f"{info.format.upper()} does not decode")
    if messages:
        raise HanddataError(where, None, f"corrupt {info.format.upper()} data ({messages[0].strip()})")
    return pixels
