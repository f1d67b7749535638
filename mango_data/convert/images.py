"""Camera frames at the dataset's image size.

Frames are resized whole (no crop; RoboFactory's 320×240 becomes square, the aspect ratio is not kept) with PIL's
``BOX`` filter: each output pixel is the area-weighted mean of the source pixels it covers (area averaging, the
right filter for downsampling; no ringing, no aliasing from point sampling). Frames already at the size are copied
unchanged.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

RESIZE = "PIL Image.resize, Resampling.BOX (area average), full frame, aspect ratio not kept"


def resize_frames(frames: np.ndarray, size: int) -> np.ndarray:
    """uint8 [L, H, W, 3] → uint8 [L, size, size, 3]."""
    if frames.shape[1:3] == (size, size):
        return np.ascontiguousarray(frames)
    out = np.empty((frames.shape[0], size, size, 3), dtype=np.uint8)
    for i, frame in enumerate(frames):
        out[i] = np.asarray(Image.fromarray(frame).resize((size, size), Image.Resampling.BOX))
    return out
