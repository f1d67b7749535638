"""The one check of a source array's dtype, called by every reader before an array is read or cast.

A source file declares each array's dtype, and a cast would take whatever it declares: ``astype(np.float32)`` drops
a complex number's imaginary part, reads a one-field record as its field, and parses strings. So every array a
reader takes from a file (OGBench npz members, ManiSkill / RoboFactory HDF5 datasets, Diffusion Policy zarr arrays,
LeRobot parquet columns, MCAP message fields) is checked here against the kinds its role allows, and anything else
(complex, record, object, string, bytes, datetime, timedelta, void) is refused in one line naming the file and the
array:

- ``numbers``: states, actions, flags, success: bool, signed or unsigned integers, floats;
- ``integers``: episode ends and indices: signed or unsigned integers;
- ``image``: camera frames: uint8.
"""

from __future__ import annotations

import numpy as np

from mango_data.errors import MangoError

ROLES = {"numbers": ("biuf", "bool, integer or float values"), "integers": ("iu", "integers"),
         "image": ("u", "uint8 pixels")}  # fmt: skip
KINDS = {"b": "bools", "f": "floats", "c": "complex numbers", "O": "Python objects", "S": "bytes", "U": "strings",
         "M": "datetimes", "m": "timedeltas", "V": "raw bytes (a void dtype)", "T": "strings"}  # fmt: skip


def _what(dtype: np.dtype) -> str:
    if dtype.names is not None:
        return "records"
    if dtype.subdtype is not None:
        return "sub-arrays"
    if dtype.kind in "iu":
        return f"{dtype.itemsize * 8}-bit integers"
    return KINDS.get(dtype.kind, f"values of kind {dtype.kind!r}")


def as_dtype(dtype: object) -> np.dtype | None:
    """``dtype`` as a numpy dtype: a numpy dtype, anything ``np.dtype`` takes, or a pyarrow type (its pandas/numpy
    equivalent: strings, structs, lists and decimals become object, timestamps datetime64); None if it has none."""
    if isinstance(dtype, np.dtype):
        return dtype
    to_numpy = getattr(dtype, "to_pandas_dtype", None)
    try:
        return np.dtype(to_numpy() if callable(to_numpy) else dtype)
    except (TypeError, ValueError, NotImplementedError):
        return None


def check_dtype(dtype: object, key: str, where: str, role: str = "numbers") -> np.dtype:
    """``dtype`` (numpy, h5py, zarr or pyarrow) as a numpy dtype if the array ``key`` of ``where`` may hold it in
    ``role`` (``numbers``, ``integers``, ``image``); a one-line MangoError naming both otherwise."""
    kinds, allowed = ROLES[role]
    dt = as_dtype(dtype)
    ok = dt is not None and dt.names is None and dt.subdtype is None and dt.kind in kinds and (
        role != "image" or dt.itemsize == 1)  # fmt: skip
    if not ok:
        arrow = not isinstance(dtype, np.dtype) and hasattr(dtype, "to_pandas_dtype")
        if dt is None or (arrow and dt.kind == "O"):  # strings, structs, decimals...: the arrow type says best
            what = f"{dtype} values" + (" (arrow type)" if arrow else "")
        else:
            what = f"{_what(dt)} ({'arrow type' if arrow else 'dtype'} {dtype if arrow else dt})"
        raise MangoError(f"{where}: '{key}' holds {what}; Mango reads {allowed} there")
    return dt
