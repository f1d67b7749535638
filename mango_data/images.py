"""Camera frames at the dataset's image size, S×S: one home for the converter (``convert.entities``), ManiSkill's
closed-loop rollouts (``sim.maniskill_rollout``) and the learner's manipulation evaluation, which must all fit a
frame the same way.

A frame that is not square is fitted to the square one of three ways (``--image-fit``, ``params.image_fit``):

- ``crop`` (the default): the centred square of side min(H, W) is resized to S×S, so the aspect ratio is kept and
  the ends of the long side are cut (RoboFactory's 320×240: 40 columns at each side). This is what a vision
  pipeline does by default (torchvision's ``Resize`` of the short side then ``CenterCrop``, as the pretrained
  encoders R3M, VIP and ImageNet ResNets expect): objects keep their shape and no pixel is invented.
- ``pad``: the whole frame is resized to fit inside S×S, aspect ratio kept, and centred on black (0) bands
  (letterboxing): nothing is cut, and the bands carry no information.
- ``stretch``: the whole frame is resized to S×S, aspect ratio not kept (what Mango did before; datasets without
  ``params.image_fit`` were made this way).

Resizing uses PIL's ``BOX`` filter: each output pixel is the area-weighted mean of the source pixels it covers
(area averaging, the right filter for downsampling; no ringing, no aliasing from point sampling). Square frames are
resized whole whatever the fit (the three agree), and frames already S×S are copied unchanged.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from mango_data.errors import MangoError
from mango_data.format.spec import IMAGE_FITS

DEFAULT_FIT = "crop"
RESIZE = "PIL Image.resize, Resampling.BOX (area average), full frame, aspect ratio not kept"  # stretch, and square
_RESIZE = {
    "stretch": RESIZE,
    "crop": "PIL Image.resize, Resampling.BOX (area average), centred square crop, aspect ratio kept",
    "pad": "PIL Image.resize, Resampling.BOX (area average), whole frame centred on black bands, aspect ratio kept",
}


def check_fit(fit: object, what: str = "--image-fit") -> str:
    """``fit`` if it is one of crop, pad, stretch; a one-line MangoError otherwise."""
    if fit not in IMAGE_FITS:
        raise MangoError(f"{what}: expected one of {', '.join(IMAGE_FITS)}, got {fit!r}")
    return str(fit)


def resize_description(fit: str) -> str:
    """What ``params.image_resize`` says about frames fitted with ``fit``."""
    return _RESIZE[check_fit(fit)]


def fit_frame(frame: np.ndarray, size: int, fit: str = DEFAULT_FIT) -> np.ndarray:
    """One uint8 [H, W, 3] frame → uint8 [size, size, 3], fitted by ``fit`` (``fit`` already checked)."""
    h, w = frame.shape[:2]
    if (h, w) == (size, size):
        return np.array(frame, dtype=np.uint8, order="C")
    box, target, at = None, (size, size), (0, 0)
    if h != w and fit == "crop":
        side = min(h, w)
        left, top = (w - side) // 2, (h - side) // 2
        box = (left, top, left + side, top + side)
    elif h != w and fit == "pad":
        scale = size / max(h, w)
        target = (max(1, round(w * scale)), max(1, round(h * scale)))
        at = ((size - target[1]) // 2, (size - target[0]) // 2)  # (row, column) of the frame's top-left corner
    img = np.asarray(Image.fromarray(frame).resize(target, Image.Resampling.BOX, box=box))
    if target == (size, size):
        return np.ascontiguousarray(img)
    out = np.zeros((size, size, 3), dtype=np.uint8)
    out[at[0] : at[0] + target[1], at[1] : at[1] + target[0]] = img
    return out


def resize_frames(frames: np.ndarray, size: int, fit: str = DEFAULT_FIT) -> np.ndarray:
    """uint8 [L, H, W, 3] → uint8 [L, size, size, 3], a non-square frame fitted by ``fit`` (crop, pad, stretch)."""
    check_fit(fit, "image fit")
    if frames.shape[1:3] == (size, size):
        return np.ascontiguousarray(frames)
    out = np.empty((frames.shape[0], size, size, 3), dtype=np.uint8)
    for i, frame in enumerate(frames):
        out[i] = fit_frame(frame, size, fit)
    return out
