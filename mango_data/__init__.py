"""mango_data: goal-conditioned multi-agent datasets (Mango shard format v1)."""

__version__ = "0.1.0"

from mango_data.dataset import Dataset, ValidationReport, open_dataset, validate  # noqa: E402
from mango_data.errors import MangoError  # noqa: E402

open = open_dataset  # noqa: A001  (mango_data.open(path) is the public entry point)

__all__ = ["Dataset", "MangoError", "ValidationReport", "__version__", "open", "open_dataset", "validate"]
