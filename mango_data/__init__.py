"""mango_data: goal-conditioned multi-agent datasets (Mango shard format v1)."""

__version__ = "0.1.0"

import mango_data.codecs  # noqa: F401  (zarr decodes zstd chunks through BoundedZstdCodec)
from mango_data.dataset import Dataset, ValidationReport, open_dataset, validate
from mango_data.errors import MangoError

open = open_dataset

__all__ = ["Dataset", "MangoError", "ValidationReport", "__version__", "open", "open_dataset", "validate"]
