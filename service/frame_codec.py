"""Decoding camera frames from base64 PNG/JPEG, refusing bombs before they are decoded."""

from __future__ import annotations

import base64
import binascii
import io
import warnings

import numpy as np
from PIL import Image

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"


class ImageError(ValueError):
    pass


def decode_image(data: str, max_pixels: int) -> np.ndarray:
    """base64 PNG or JPEG -> uint8 RGB (H, W, 3). The header's size is checked against
    ``max_pixels`` before any pixel is decoded."""
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError):
        raise ImageError("is not valid base64") from None
    if not (raw.startswith(PNG_MAGIC) or raw.startswith(JPEG_MAGIC)):
        raise ImageError("is not a PNG or JPEG image")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(raw))  # reads the header only
            w, h = img.size
            if w * h > max_pixels:
                raise ImageError(f"is {w}x{h} pixels, over the limit of {max_pixels}")
            if img.format not in ("PNG", "JPEG"):
                raise ImageError("is not a PNG or JPEG image")
            img = img.convert("RGB")
    except ImageError:
        raise
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise ImageError("cannot be decoded as PNG or JPEG") from None
    return np.asarray(img, dtype=np.uint8)


def encode_png(frame: np.ndarray) -> str:
    """uint8 RGB (H, W, 3) -> base64 PNG."""
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()
