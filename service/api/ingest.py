"""Decoding and validation of an ingested frame (multipart parts -> ``service.records.Frame``)."""

from __future__ import annotations

import io
import json
import math

import numpy as np

from service.errors import InvalidInput
from service.records import Frame
from service.sources import base as sources

MAX_SIDE = 8192
"""Largest accepted image side, pixels."""
MAX_MATRIX_CHARS = 4096
"""Longest accepted JSON text of a pose or intrinsics matrix."""


def image_size(data: bytes, what: str) -> tuple[int, int]:
    """(width, height) of a PNG or JPEG read from its header only (nothing is decoded).

    Raises:
        InvalidInput: not a PNG or JPEG, or a side outside 8..MAX_SIDE pixels.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as img:
            w, h = img.size
            fmt = img.format
    except Image.DecompressionBombError as exc:
        raise InvalidInput(
            f"{what}'s header claims more than {2 * (Image.MAX_IMAGE_PIXELS or 0)} pixels; expected sides between 8 "
            f"and {MAX_SIDE} pixels"
        ) from exc
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise InvalidInput(f"{what} cannot be decoded: {exc}; expected a PNG or JPEG image") from exc
    if fmt not in ("PNG", "JPEG", "MPO"):
        raise InvalidInput(f"{what} is {fmt}; expected a PNG or JPEG image")
    if max(w, h) > MAX_SIDE or min(w, h) < 8:
        raise InvalidInput(f"{what} is {w}x{h}; expected sides between 8 and {MAX_SIDE} pixels")
    return int(w), int(h)


def _npy_header(data: bytes) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of an ``.npy`` from its header, checked against the bytes that follow it.

    Raises:
        InvalidInput: an unreadable header, a side beyond MAX_SIDE, or fewer bytes than the header claims.
    """
    buf = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(buf)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(buf)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(buf)
    except (ValueError, OSError, SyntaxError) as exc:
        raise InvalidInput(f"depth .npy header cannot be read: {exc}") from exc
    if len(shape) != 2 or max(shape, default=0) > MAX_SIDE:
        raise InvalidInput(
            f"depth .npy header claims shape {shape}; expected (H, W) with sides of at most {MAX_SIDE}"
        )
    need = int(np.prod(shape)) * dtype.itemsize
    if len(data) - buf.tell() < need:
        raise InvalidInput(
            f"depth .npy header claims shape {shape} ({need} bytes) but {len(data) - buf.tell()} follow it"
        )
    return shape, dtype


def decode_rgb(data: bytes) -> np.ndarray:
    """PNG or JPEG bytes -> (H, W, 3) uint8 RGB.

    Raises:
        InvalidInput: not a decodable 8-bit colour image.
    """
    import cv2

    if not data:
        raise InvalidInput("rgb is empty; expected a PNG or JPEG colour image")
    image_size(data, "rgb")
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InvalidInput("rgb cannot be decoded; expected a PNG or JPEG colour image")
    if img.dtype != np.uint8:
        raise InvalidInput(f"rgb has dtype {img.dtype}; expected 8 bits per channel")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise InvalidInput(f"rgb has {img.shape[2]} channels; expected 3 (RGB) or 4 (RGBA)")
    return np.ascontiguousarray(img)


def decode_depth(data: bytes, filename: str, depth_scale: float | None) -> np.ndarray:
    """16-bit PNG (value / depth_scale = metres) or float32 ``.npy`` (metres) -> (H, W) float32 metres.

    Raises:
        InvalidInput: another format or dtype, a missing or non-positive depth_scale for PNG, negative depths.
    """
    import cv2

    if not data:
        raise InvalidInput("depth is empty; expected a 16-bit PNG or a float32 .npy")
    if data[:6] == b"\x93NUMPY":
        _npy_header(data)
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise InvalidInput(f"depth .npy cannot be read: {exc}") from exc
        if arr.dtype != np.float32 or arr.ndim != 2:
            raise InvalidInput(
                f"depth .npy is {arr.dtype} with shape {arr.shape}; expected float32 (H, W) metres"
            )
        depth = arr.astype(np.float32, copy=True)
        if depth_scale not in (None, 1.0):
            raise InvalidInput("depth_scale applies to 16-bit PNG depth; a float32 .npy is already in metres")
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        image_size(data, "depth")
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.dtype != np.uint16 or img.ndim != 2:
            got = "undecodable" if img is None else f"{img.dtype} with shape {img.shape}"
            raise InvalidInput(f"depth PNG is {got}; expected a single-channel 16-bit PNG")
        if depth_scale is None or not math.isfinite(depth_scale) or depth_scale <= 0:
            raise InvalidInput(
                f"depth_scale must be a positive number for 16-bit PNG depth (units per metre, e.g. 1000 for mm, "
                f"5000 for TUM), got {depth_scale!r}"
            )
        depth = img.astype(np.float32) / np.float32(depth_scale)
    else:
        raise InvalidInput(
            f"depth {filename!r} is neither a PNG nor a .npy; expected a 16-bit PNG or a float32 .npy"
        )
    finite = depth[np.isfinite(depth)]
    if finite.size and float(finite.min()) < 0:
        raise InvalidInput("depth has negative values; expected metres >= 0 (0 or NaN: no measurement)")
    return np.asarray(depth, dtype=np.float32)


def parse_matrix(text: str, shape: tuple[int, int], what: str) -> np.ndarray:
    """A JSON list of lists (or a flat list) of finite numbers -> float64 matrix of ``shape``.

    Raises:
        InvalidInput: not JSON, wrong shape, non-finite values.
    """
    if len(text) > MAX_MATRIX_CHARS:
        raise InvalidInput(
            f"{what} is {len(text)} characters long; expected a {shape[0]}x{shape[1]} JSON array of at most "
            f"{MAX_MATRIX_CHARS} characters"
        )
    try:
        value = json.loads(text)
        arr = np.asarray(value, dtype=np.float64)
    except (ValueError, TypeError, RecursionError) as exc:
        raise InvalidInput(
            f"{what} is not a JSON array of numbers: {exc}; expected {shape[0]}x{shape[1]}"
        ) from exc
    if arr.size != shape[0] * shape[1] or arr.ndim not in (1, 2) or (arr.ndim == 2 and arr.shape != shape):
        raise InvalidInput(f"{what} has shape {list(arr.shape)}; expected {shape[0]}x{shape[1]}")
    arr = arr.reshape(shape)
    if not np.isfinite(arr).all():
        raise InvalidInput(f"{what} has non-finite values; expected finite numbers")
    return arr


def check_pose(T: np.ndarray) -> None:
    """A rigid camera-to-world transform: orthonormal rotation with det +1, last row [0, 0, 0, 1], and the file
    readers' checks (``service.sources.base.check_pose``: finite, translation within ``MAX_TRANSLATION_M``).

    Raises:
        InvalidInput: with the violated property.
    """
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise InvalidInput(f"pose last row is {T[3].tolist()}; expected [0, 0, 0, 1]")
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > 1e-3:
        raise InvalidInput(
            f"pose rotation is not orthonormal (max |R R^T - I| = {err:.3g}); expected a rigid transform"
        )
    if np.linalg.det(R) < 0:
        raise InvalidInput("pose rotation has determinant -1 (a reflection); expected a proper rotation")
    sources.check_pose(T, "pose")


def check_intrinsics(K: np.ndarray, width: int, height: int) -> None:
    """Pinhole intrinsics: zero skew row, last row [0, 0, 1], principal point inside the image, and the file
    readers' checks (``service.sources.base.check_intrinsics``: finite, fx, fy within ``FOCAL_RANGE_PX``).

    Raises:
        InvalidInput: with the violated property.
    """
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0 or K[0, 1] != 0:
        raise InvalidInput(f"intrinsics {K.tolist()} are not [[fx,0,cx],[0,fy,cy],[0,0,1]]")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InvalidInput(f"intrinsics focal lengths fx={K[0, 0]}, fy={K[1, 1]}; expected positive pixels")
    if not (0 <= K[0, 2] <= width and 0 <= K[1, 2] <= height):
        raise InvalidInput(f"principal point ({K[0, 2]}, {K[1, 2]}) lies outside the {width}x{height} image")
    sources.check_intrinsics(K, "intrinsics")


def build_frame(
    rgb_bytes: bytes,
    depth_bytes: bytes,
    depth_name: str,
    depth_scale: float | None,
    pose_json: str,
    intrinsics_json: str,
    timestamp: float,
) -> Frame:
    """Validate every part and assemble the frame (index assigned later by the spool).

    Raises:
        InvalidInput: the first problem found, with what was expected.
    """
    if not math.isfinite(timestamp):
        raise InvalidInput(f"timestamp {timestamp!r} is not finite; expected seconds")
    rgb = decode_rgb(rgb_bytes)
    depth = decode_depth(depth_bytes, depth_name, depth_scale)
    h, w = rgb.shape[:2]
    if max(h, w) > MAX_SIDE or min(h, w) < 8:
        raise InvalidInput(f"rgb is {w}x{h}; expected sides between 8 and {MAX_SIDE} pixels")
    if depth.shape != (h, w):
        raise InvalidInput(
            f"depth is {depth.shape[1]}x{depth.shape[0]} but rgb is {w}x{h}; expected the same size"
        )
    T = parse_matrix(pose_json, (4, 4), "pose")
    check_pose(T)
    K = parse_matrix(intrinsics_json, (3, 3), "intrinsics")
    check_intrinsics(K, w, h)
    return Frame(frame_idx=-1, timestamp=float(timestamp), rgb=rgb, depth=depth, K=K, T_world_cam=T)
