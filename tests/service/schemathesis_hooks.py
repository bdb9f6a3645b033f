"""schemathesis hooks for the contract test (``SCHEMATHESIS_HOOKS``): real PNG frames for the
OpenAPI's ``image`` format, at the size the test server's model takes (``DWAM_TEST_IMAGE_SIZE``)."""

import base64
import io
import os

import numpy as np
import schemathesis
from hypothesis import strategies as st
from PIL import Image

WIDTH, HEIGHT = (int(v) for v in os.environ.get("DWAM_TEST_IMAGE_SIZE", "64x32").split("x"))


def _png(seed: int) -> str:
    img = np.random.default_rng(seed).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


schemathesis.openapi.format("image", st.integers(0, 2**32 - 1).map(_png))
