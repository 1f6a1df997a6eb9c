"""Tello camera facts and the JPEG helpers every camera publisher and subscriber uses."""

from __future__ import annotations

import cv2
import numpy as np

from shared.messages import CameraHeader, MessageError

#: Tello camera: 960x720, ~82.6 deg diagonal, i.e. about 70 x 56 degrees (4:3), fixed, forward.
TELLO_WIDTH = 960
TELLO_HEIGHT = 720
HFOV_DEG = 70.0
VFOV_DEG = 56.0
#: Frames bigger than this are refused before decoding (a 960x720 JPEG is ~50-150 KB).
MAX_JPEG_BYTES = 4 * 1024 * 1024
MAX_PIXELS = 4096 * 4096


def encode_jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    """JPEG bytes of an RGB uint8 image (H, W, 3)."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {rgb.dtype} {rgb.shape}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def decode_jpeg(data: bytes | bytearray | memoryview, header: CameraHeader | None = None) -> np.ndarray:
    """RGB uint8 (H, W, 3) from JPEG bytes; raises :class:`MessageError` on anything else.

    A grayscale JPEG is expanded to three channels (a camera may send one); a frame whose size
    disagrees with its header, or one too large, is refused.
    """
    n = len(data)
    if n == 0:
        raise MessageError("empty_frame", "empty camera payload")
    if n > MAX_JPEG_BYTES:
        raise MessageError("too_large", f"camera payload of {n} bytes is over {MAX_JPEG_BYTES}")
    arr = np.frombuffer(bytes(data), dtype=np.uint8)
    img = cv2.imdecode(arr, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MessageError("corrupt_jpeg", f"camera payload of {n} bytes is not a decodable image")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    h, w = img.shape[:2]
    if h * w > MAX_PIXELS:
        raise MessageError("too_large", f"frame of {w}x{h} pixels is over the limit")
    if header is not None and (header.width, header.height) != (w, h):
        raise MessageError(
            "wrong_size", f"frame is {w}x{h} but its header says {header.width}x{header.height}"
        )
    return img
