"""mango_data: goal-conditioned multi-agent datasets (Mango shard format v2)."""

import mango_data.format.codecs  # noqa: F401  (zarr decodes zstd chunks through BoundedZstdCodec)
from mango_data.errors import MangoError
from mango_data.format.reader import Dataset, open_dataset
from mango_data.format.validate import ValidationReport, validate
from mango_data.version import __version__

open = open_dataset

__all__ = ["Dataset", "MangoError", "ValidationReport", "__version__", "open", "open_dataset", "validate"]
