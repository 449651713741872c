"""Image files of a dataset: RGB, 16-bit depth and binary masks (PNG, or JPEG for RGB).

In memory: RGB is (H, W, 3) uint8 in RGB order, depth is the raw (H, W) uint16
of the file (metres = raw * depth_scale / 1000), masks are (H, W) bool.
Writes are atomic; reads verify that the file decodes completely.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pvbench.dataset.atomic import atomic_write_bytes
from pvbench.errors import DatasetError

try:  # libpng prints to stderr on a broken file; the error we raise says it better
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
except AttributeError:  # pragma: no cover - old OpenCV
    pass

_PNG_END = b"IEND\xaeB`\x82"
RGB_SUFFIXES = (".png", ".jpg", ".jpeg")


#: PNG encoder settings per kind of image, chosen by timing on rendered data
#: (zlib level 1 throughout). Photographs and noisy renders: the "sub" row
#: filter and Huffman coding only (no match search: the sensor grain of a
#: render leaves little to match): 8.2 vs 11.3 ms per 640x480 render for
#: libpng's default, files 20% larger (534 vs 443 KB).
#: Depth maps and masks (mostly flat): no filter and run-length matching,
#: about twice as fast as the default and smaller.
PNG_PHOTO = (cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB,
             cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY)
PNG_FLAT = (cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE,
            cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE)


def encode_png(array: np.ndarray, compression: int | None = None, flat: bool | None = None) -> bytes:
    """PNG bytes of an (H, W), (H, W, 3) uint8 or (H, W) uint16 array (3 channels: RGB order).

    Args:
        compression: a zlib level (0-9) instead of the tuned settings.
        flat: use the depth / mask settings (default: for 2-D arrays).
    """
    if flat is None:
        flat = array.ndim == 2
    params = list(PNG_FLAT if flat else PNG_PHOTO)
    if compression is not None:
        params[1] = int(compression)
    if array.ndim == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", array, params)
    if not ok:  # pragma: no cover - only for unsupported dtypes
        raise ValueError(f"cannot encode array of shape {array.shape} dtype {array.dtype} as PNG")
    return buf.tobytes()


def encode_rgb(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG bytes."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    return encode_png(rgb)


def encode_depth(depth_raw: np.ndarray) -> bytes:
    """(H, W) uint16 raw depth -> 16-bit PNG bytes."""
    if depth_raw.dtype != np.uint16 or depth_raw.ndim != 2:
        raise ValueError(f"depth must be (H, W) uint16, got {depth_raw.shape} {depth_raw.dtype}")
    return encode_png(depth_raw)


def encode_mask(mask: np.ndarray) -> bytes:
    """(H, W) bool -> 8-bit PNG bytes with 0 / 255."""
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got {mask.shape}")
    return encode_png(np.where(mask, 255, 0).astype(np.uint8))


def write_rgb(path: str | Path, rgb: np.ndarray) -> None:
    """(H, W, 3) uint8 RGB -> PNG, atomically."""
    atomic_write_bytes(path, encode_rgb(rgb))


def write_depth(path: str | Path, depth_raw: np.ndarray) -> None:
    """(H, W) uint16 raw depth -> 16-bit PNG, atomically."""
    atomic_write_bytes(path, encode_depth(depth_raw))


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    """(H, W) bool -> 8-bit PNG with 0 / 255, atomically."""
    atomic_write_bytes(path, encode_mask(mask))


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(path, f"{what} file not found") from None
    except OSError as exc:
        raise DatasetError(path, f"cannot read {what} file ({exc})") from None


def _decode(path: Path, data: bytes, what: str, flags: int) -> np.ndarray:
    if path.suffix.lower() == ".png" and not data.rstrip(b"\0").endswith(_PNG_END):
        raise DatasetError(path, f"{what} PNG is truncated (no IEND chunk)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise DatasetError(path, f"{what} file does not decode as an image (corrupt or truncated)")
    return img


def read_rgb(path: str | Path) -> np.ndarray:
    """PNG/JPEG -> (H, W, 3) uint8 RGB (grey images are expanded)."""
    path = Path(path)
    img = _decode(path, _read_bytes(path, "rgb"), "rgb", cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(path: str | Path) -> np.ndarray:
    """16-bit PNG -> (H, W) uint16 raw depth."""
    path = Path(path)
    img = _decode(path, _read_bytes(path, "depth"), "depth", cv2.IMREAD_UNCHANGED)
    if img.ndim != 2 or img.dtype != np.uint16:
        raise DatasetError(path, f"depth must be a single-channel 16-bit PNG, got {img.dtype} with shape {img.shape}")
    return img


def read_mask(path: str | Path) -> np.ndarray:
    """8-bit PNG -> (H, W) bool (non-zero is inside)."""
    path = Path(path)
    img = _decode(path, _read_bytes(path, "mask"), "mask", cv2.IMREAD_UNCHANGED)
    if img.ndim == 3:
        img = img[..., 0]
    return img > 0


def find_rgb(folder: Path, stem: str) -> Path | None:
    """The RGB file ``<stem>.png|.jpg|.jpeg`` in ``folder``, or None."""
    for suffix in RGB_SUFFIXES:
        p = folder / f"{stem}{suffix}"
        if p.is_file():
            return p
    return None
