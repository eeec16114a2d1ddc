"""WildHands' pixel and coordinate conventions, written out (ap229997/hands@83032775, common/data_utils.py).

Every WildHands dataset class maps the whole image into a 224 px square (the letterbox: centre = image centre,
side h = max(W, H); `rgb_processing`, `j2d_processing`), then cuts each hand's crop out of that 224 px image
(`crop_and_pad`). In 224 px letterbox coordinates:
- a point: x' = A [x, y, 1] (`get_transform`: scale 224 / h, rotation by the augmentation angle about the centre),
  then `transform()` truncates toward zero and adds one (data_utils.py:42-44): the 2D targets are integers;
- the image: Gaussian blur (5x5, sigma 8) of the full image, then a bicubic warp with the same affine
  (`generate_patch_image`, data_utils.py:94-133, 182-204): a 1920 px frame reaches 224 px through a 5 px blur;
- a hand crop: a square of side scale x max(w, h) of its integer box, centred on the box's integer midpoint,
  warped bicubic from the 224 px image (`crop_and_pad`, data_utils.py:495-509); the crop box returned is
  [mid - side // 2, mid + side // 2] clipped to [0, 223], int16;
- intrinsics: fx' = k fx, cx' = k (cx - (W/2 - h/2)) with k = 224 / h (`get_aug_intrix`, data_utils.py:388-420);
  without intrinsics f = 1000 x 224 / h, c = 112 (`get_wp_intrix`);
- masks: cut to the hand's box in image pixels, warped nearest-neighbour with the same affine, no blur
  (`mask_processing`, epic_seg_dataset.py:133-165).
`augmentation_draw` samples WildHands' `augm_params` (data_utils.py:136-179) from a seeded generator.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np

RES = 224
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)  # args.img_norm_mean (src/parsers/parser.py:45)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
BLUR_KERNEL, BLUR_SIGMA = 5, 8.0  # generate_patch_image's anti-aliasing
WEAK_PERSPECTIVE_FOCAL = 1000.0  # args.focal_length, in full-image pixels
_BUFFERS = threading.local()  # letterbox_image's image buffer, one per thread (FrameStream prefetches in threads)


@dataclass(frozen=True)
class Augmentation:
    """One sample's draw of WildHands' augm_params: flip (0/1), per-channel colour gains pn (3,), rotation (deg).
    Scale is 1 for every class here (each sets augm_dict["sc"] = 1.0 for its egocentric camera)."""

    flip: int = 0
    pn: tuple[float, float, float] = (1.0, 1.0, 1.0)
    rot: float = 0.0


def augmentation_draw(rng: np.random.Generator, flip_prob: float = 0.0, noise_factor: float = 0.4,
                      rot_factor: float = 30.0, scale_factor: float = 0.25) -> Augmentation:
    """augm_params(is_train=True, ...) with numpy's legacy draws replaced by `rng`, in the same order."""
    flip = int(rng.uniform() <= flip_prob)
    pn = rng.uniform(1 - noise_factor, 1 + noise_factor, 3)
    rot = min(2 * rot_factor, max(-2 * rot_factor, rng.standard_normal() * rot_factor))
    rng.standard_normal()  # the scale draw (sc): overridden to 1 by every egocentric class
    if rng.uniform() <= 0.6:  # "but it is zero with probability 3/5"
        rot = 0.0
    return Augmentation(flip, tuple(float(p) for p in pn), float(rot))


def jitter_box(box_xywh: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """jitter_bbox (data_utils.py:463-480): the centre moves by up to 20% of the size, the size stays."""
    rng.random()  # the scale jitter's draw (unused: new_size = ori_size)
    x0, y0, w, h = (float(v) for v in box_xywh)
    shift = (rng.random(2) * 0.4 - 0.2) * np.array([w, h])
    centre = np.array([x0 + w / 2, y0 + h / 2]) + shift
    return np.array([centre[0] - w / 2, centre[1] - h / 2, w, h], np.float32)


def letterbox_matrix(size: tuple[int, int], rot: float = 0.0, centre: tuple[float, float] | None = None
                     ) -> np.ndarray:
    """The 2x3 affine from image pixels to the 224 px letterbox (get_transform with rotation), float64.
    `centre` defaults to (W/2, H/2)."""
    w, h = size
    cx, cy = centre if centre is not None else (w / 2, h / 2)
    side = float(max(w, h))
    t = np.array([[RES / side, 0, RES * (-cx / side + 0.5)], [0, RES / side, RES * (-cy / side + 0.5)], [0, 0, 1]])
    if rot:
        a = np.deg2rad(-rot)  # get_transform: rot = -rot "to match direction of rotation from cropping"
        r = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        to_origin = np.array([[1, 0, -RES / 2], [0, 1, -RES / 2], [0, 0, 1]])
        back = np.array([[1, 0, RES / 2], [0, 1, RES / 2], [0, 0, 1]])
        t = back @ r @ to_origin @ t
    return t[:2]


def patch_matrix(cx: float, cy: float, side: float, rot: float = 0.0) -> np.ndarray:
    """gen_trans_from_patch_cv(cx, cy, side, side, 224, 224, 1.0, rot): the float32 affine OpenCV warps with."""
    a = np.pi * rot / 180
    down = np.array([-np.sin(a) * side / 2, np.cos(a) * side / 2], np.float32)  # rotate_2d([0, side / 2], a)
    right = np.array([np.cos(a) * side / 2, np.sin(a) * side / 2], np.float32)
    centre = np.array([cx, cy], np.float32)
    src = np.stack([centre, centre + down, centre + right]).astype(np.float32)
    dst = np.array([[RES / 2, RES / 2], [RES / 2, RES], [RES, RES / 2]], np.float32)
    return cv2.getAffineTransform(src, dst).astype(np.float32)


def points(matrix: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Continuous 224 px positions of image points (N, 2)."""
    uv = np.asarray(uv, np.float64)
    return uv @ matrix[:, :2].T + matrix[:, 2]


def quantise(matrix: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """j2d_processing's positions: transform(kp + 1) = int(A [kp, 1]) + 1, truncation toward zero (data_utils.py:
    42-44, 280-286). (N, 2) image px -> (N, 2) float64 integers in 224 px."""
    return np.trunc(points(matrix, uv)) + 1


def normalised(uv224: np.ndarray) -> np.ndarray:
    """normalize_kp2d_np then j2d_processing's cast: 2 u / 224 - 1 as float32 (the boxes computed from these
    values are float32 arithmetic, then truncated: 124 px can come back as 123)."""
    return (2.0 * np.asarray(uv224, np.float64) / RES - 1.0).astype(np.float32)


def letterbox_image(bgr: np.ndarray, size: tuple[int, int], rot: float, pn, centre=None) -> np.ndarray:
    """rgb_processing of read_img's image: the decoder's (H, W, 3) BGR uint8 -> (224, 224, 3) float32 RGB in [0, 1],
    the RGB float32 image blurred at full resolution, warped bicubic, with the colour gains.

    Without rotation only the bands of rows the warp reads are converted and blurred, each with 2 rows of context
    either side (OpenCV's reflect-101 border at the image's edges, as for the whole image): a blurred pixel depends
    on its 5x5 neighbourhood alone and each row keeps its full width, so the rows read are the whole image's blur,
    bit for bit (a 2800 x 2000 frame: 36% of its rows are read, 68% converted and blurred; a 1920 x 1080 one: all of
    them); the rows never read stay zero. A rotated warp reads nearly every row (and images under 6 rows have no
    inner rows): the whole image is blurred."""
    w, h = size
    cx, cy = centre if centre is not None else (w / 2, h / 2)
    matrix = patch_matrix(cx, cy, int(max(w, h)), rot)
    if rot or h <= BLUR_KERNEL:
        source = cv2.GaussianBlur(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32), (BLUR_KERNEL, BLUR_KERNEL),
                                  BLUR_SIGMA)
    else:  # each band of rows read, with its context, converted and blurred where it lies; the rest stays zero
        reach = BLUR_KERNEL // 2
        runs = _runs(_rows_read(matrix, h), 2 * reach)
        source = _band_buffer((h, w, 3), runs)
        for first, end in runs:
            band = source[max(first - reach, 0):min(end + reach, h)]
            band[...] = cv2.cvtColor(bgr[max(first - reach, 0):min(end + reach, h)], cv2.COLOR_BGR2RGB)
            cv2.GaussianBlur(band, (BLUR_KERNEL, BLUR_KERNEL), BLUR_SIGMA, dst=band)
    patch = cv2.warpAffine(source, matrix, (RES, RES), flags=cv2.INTER_CUBIC)
    patch = np.clip(patch * np.asarray(pn, np.float32), 0.0, 255.0)
    return (patch / 255.0).astype(np.float32)


def _rows_read(matrix: np.ndarray, height: int, margin: float = 0.25) -> np.ndarray:
    """The image rows an unrotated bicubic warp (`matrix`: image -> 224 px) reads: floor(y) - 1 .. floor(y) + 2 of
    each output row's source y, widened by `margin` px for OpenCV's 1/32 px fixed-point coordinates; sorted."""
    inverse = cv2.invertAffineTransform(matrix.astype(np.float64))
    y = inverse[1, 1] * np.arange(RES) + inverse[1, 2]  # no rotation: x does not move y
    first = np.floor(y - margin).astype(np.int64) - 1
    last = np.floor(y + margin).astype(np.int64) + 2
    read = np.zeros(height, bool)
    for a, b in zip(first.clip(0, height), (last + 1).clip(0, height)):
        read[a:b] = True
    return np.flatnonzero(read)


def _band_buffer(shape: tuple[int, int, int], runs: list[tuple[int, int]]) -> np.ndarray:
    """The calling thread's float32 image buffer for these bands of rows: zeros when first made, then reused while
    the same bands are written (the same image size and centre), so the rows outside them stay zero and its pages
    are faulted in once (up to one image of float32 per thread, of which only the bands are touched)."""
    key = (shape, tuple(runs))
    held = getattr(_BUFFERS, "held", None)
    if held is None or held[0] != key:
        held = _BUFFERS.held = (key, np.zeros(shape, np.float32))
    return held[1]


def _runs(rows: np.ndarray, gap: int) -> list[tuple[int, int]]:
    """Sorted `rows` as runs (first, end), rows at most `gap` apart in one run (a band's context rows then never
    overlap the next band's)."""
    if not len(rows):
        return []
    cuts = np.flatnonzero(np.diff(rows) > gap + 1)
    return [(int(rows[a]), int(rows[b - 1]) + 1) for a, b in zip(np.r_[0, cuts + 1], np.r_[cuts + 1, len(rows)])]


def crop_and_pad(image224: np.ndarray, box_xywh: np.ndarray | None, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """(crop (224, 224, 3) in [0, 1], crop box x0, y0, x1, y1 int16 clipped to [0, 223]) as crop_and_pad gives them;
    no box: the whole image and [0, 0, 223, 223] (int64, as the official np.array of ints)."""
    if box_xywh is None:
        return np.clip(image224, 0, 1), np.array([0, 0, RES - 1, RES - 1])
    x0, y0 = int(box_xywh[0]), int(box_xywh[1])
    x1, y1 = int(box_xywh[0] + box_xywh[2]), int(box_xywh[1] + box_xywh[3])
    x_mid, y_mid, size = (x0 + x1) // 2, (y0 + y1) // 2, max(x1 - x0, y1 - y0)
    side = size * scale
    crop = cv2.warpAffine(image224, patch_matrix(x_mid, y_mid, side), (RES, RES), flags=cv2.INTER_CUBIC)
    box = np.array([x_mid - side // 2, y_mid - side // 2, x_mid + side // 2, y_mid + side // 2])
    return np.clip(crop, 0, 1), box.clip(0, RES - 1).astype(np.int16)


def crop_square(box_xywh: np.ndarray, scale: float) -> np.ndarray:
    """The crop crop_and_pad cuts, as a continuous x0, y0, x1, y1 square in 224 px (for crops from native pixels)."""
    x0, y0, w, h = (float(v) for v in box_xywh)
    cx, cy, half = x0 + w / 2, y0 + h / 2, scale * max(w, h) / 2
    return np.array([cx - half, cy - half, cx + half, cy + half])


def intrinsics_224(k_image: np.ndarray | None, size: tuple[int, int]) -> np.ndarray:
    """The 3x3 camera of the 224 px letterbox, float32: get_aug_intrix of the image's (fx, fy, cx, cy), or the
    weak perspective camera (f = 1000 px at full resolution, c = 112) when there is none."""
    w, h = size
    side = float(max(w, h))
    k = RES / side
    if k_image is None:
        f = WEAK_PERSPECTIVE_FOCAL * k
        return np.array([[f, 0, RES // 2], [0, f, RES // 2], [0, 0, 1]], np.float32)
    fx, fy, cx, cy = (float(v) for v in k_image)
    return np.array([[fx * k, 0, (cx - (w / 2 - side / 2)) * k], [0, fy * k, (cy - (h / 2 - side / 2)) * k], [0, 0, 1]],
                    np.float32)


def kpe_angles(box: np.ndarray, k224: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The `pos_enc` angles of a crop box in 224 px (hands_light_dataset.py:259-279): arctan2(x - cx, fx) of the
    box centre (2,) and of its corners (x0, y0), (x0, y1), (x1, y0), (x1, y1) as [ax, ay] x 4 (8,), float32."""
    box = np.asarray(box, np.float64)
    k = np.asarray(k224, np.float64)
    centre = (box[:2] + box[2:]) / 2.0
    c = np.array([np.arctan2(centre[0] - k[0, 2], k[0, 0]), np.arctan2(centre[1] - k[1, 2], k[1, 1])])
    corners = np.array([[box[0], box[1]], [box[0], box[3]], [box[2], box[1]], [box[2], box[3]]])
    a = np.arctan2(corners - k[:2, 2], np.array([k[0, 0], k[1, 1]]))
    return c.astype(np.float32), a.reshape(-1).astype(np.float32)


def mask_224(mask: np.ndarray, box_xyxy_int: np.ndarray | None, size: tuple[int, int], rot: float,
             centre=None) -> np.ndarray:
    """The `render` target: the image-pixel mask (H, W) kept inside the hand's integer box [y0:y1, x0:x1], warped
    nearest-neighbour into the 224 px letterbox (1, 224, 224) float32 0/1 (epic_seg_dataset.py:133-165)."""
    w, h = size
    cx, cy = centre if centre is not None else (w / 2, h / 2)
    kept = np.zeros(mask.shape, np.float32)
    if box_xyxy_int is not None:
        x0, y0, x1, y1 = (int(v) for v in box_xyxy_int)
        kept[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)] = mask[max(y0, 0):max(y1, 0), max(x0, 0):max(x1, 0)]
    warped = cv2.warpAffine(kept, patch_matrix(cx, cy, int(max(w, h)), rot), (RES, RES), flags=cv2.INTER_NEAREST)
    return warped[None].astype(np.float32)


def normalise_image(image01: np.ndarray) -> np.ndarray:
    """torchvision Normalize(ImageNet) of an (H, W, 3) [0, 1] image -> (3, H, W) float32."""
    chw = np.subtract(image01.transpose(2, 0, 1), IMAGENET_MEAN[:, None, None], dtype=np.float32, order="C")
    return np.divide(chw, IMAGENET_STD[:, None, None], out=chw)


def rotate_axis_angle(aa: np.ndarray, rot: float) -> np.ndarray:
    """rot_aa (data_utils.py:304-319): the global orientation turned by the in-plane rotation R_z(-rot)."""
    r = rotation_z(rot)
    rotated, _ = cv2.Rodrigues(r @ cv2.Rodrigues(np.asarray(aa, np.float64).reshape(3, 1))[0])
    return rotated[:, 0]


def rotation_z(rot: float) -> np.ndarray:
    """The camera-frame rotation matching an image rotated by `rot` degrees in the letterbox: R_z(-rot)."""
    a = np.deg2rad(-rot)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
