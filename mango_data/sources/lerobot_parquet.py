"""LeRobot's parquet files (data and episode metadata), read with pyarrow (the ``lerobot`` extra): a file's columns
after its footer is checked (its row count, the bytes its rows can take against the file's size, each column
chunk's declared size) and each column turned into numpy with its type, nulls and finiteness checked
(``mango_data.sources.lerobot`` knows which files and columns a dataset has)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mango_data import sizes
from mango_data.dtypes import check_dtype
from mango_data.errors import MangoError, one_line
from mango_data.sources.base import check_finite, open_regular

EXTRA = "pip install 'mango[lerobot]' (pyarrow and PyAV read and write LeRobot datasets)"


def pyarrow_modules():
    """(pyarrow, pyarrow.parquet), or a one-line MangoError saying what to install."""
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError:
        raise MangoError(f"pyarrow is not installed: {EXTRA}") from None
    return pyarrow, pyarrow.parquet


def _leaves(t) -> int:
    """Parquet leaf columns of an arrow type (a struct has several)."""
    if hasattr(t, "num_fields") and t.num_fields and not hasattr(t, "value_type"):
        return sum(_leaves(t.field(i).type) for i in range(t.num_fields))
    return _leaves(t.value_type) if hasattr(t, "value_type") else 1


def read_parquet(path: Path, wanted: dict[str, int], rows: int | None, what: str) -> dict:
    """Columns ``wanted`` (name -> most bytes a row of it may take) of the parquet file ``path`` as pyarrow arrays,
    after checking from its footer alone that it has ``rows`` rows, that those rows of those columns fit what the
    file's bytes can give (``mango_data.sizes``) and that no column chunk declares more uncompressed bytes than such
    rows can hold."""
    pa, pq = pyarrow_modules()
    with open_regular(path, what) as f:
        try:
            pf = pq.ParquetFile(f)
            md, schema = pf.metadata, pf.schema_arrow
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise MangoError(f"{path}: not a readable parquet file (truncated or corrupt?): {one_line(exc)}") from None
        if rows is not None and md.num_rows != rows:
            raise MangoError(f"{path}: holds {md.num_rows:,} rows; the episodes say {rows:,} ({what})")
        # the arrays the columns become, against what the file's bytes can give (its footer may lie about both)
        sizes.check(md.num_rows * sum(wanted.values()), os.fstat(f.fileno()).st_size, str(path),
                    f"{md.num_rows:,} rows of {', '.join(map(repr, wanted))}")  # fmt: skip
        first, leaf = {}, 0
        for field in schema:
            first[field.name] = (leaf, _leaves(field.type))
            leaf += first[field.name][1]
        missing = [name for name in wanted if name not in first]
        if missing:
            raise MangoError(f"{path}: has no column {missing[0]!r} ({what})")
        for g in range(md.num_row_groups):  # pyarrow's reader checks each column chunk's metadata (a damaged one
            try:  # aborts the process when read through md.row_group(g).column(j) below, pyarrow 26), one page each
                next(pf.iter_batches(batch_size=1, row_groups=[g], columns=list(wanted)), None)
            except (pa.ArrowException, OSError, ValueError) as exc:
                raise MangoError(f"{path}: cannot be read (truncated or corrupt?): {one_line(exc)}") from None
        for name, row_bytes in wanted.items():
            start, n = first[name]
            for g in range(md.num_row_groups):
                rg = md.row_group(g)
                declared = sum(rg.column(start + j).total_uncompressed_size for j in range(n))
                if declared > rg.num_rows * (row_bytes + 16) * 2 + (1 << 20):
                    raise MangoError(f"{path}: column {name!r} declares {declared:,} bytes for {rg.num_rows:,} "
                                     "rows, more than its values can take; damaged, or a size bomb")  # fmt: skip
        try:
            table = pf.read(columns=list(wanted))
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise MangoError(f"{path}: cannot be read (truncated or corrupt?): {one_line(exc)}") from None
    return {name: table.column(name).combine_chunks() for name in wanted}


def column_values(col, width: int | None, dtype, where: str, key: str, role: str = "numbers") -> np.ndarray:
    """A parquet column as numpy: [rows] for a scalar (``width`` None or a one-value list), [rows, width] for a
    list column whose every entry holds ``width`` values. Nulls and values of a type ``role`` does not allow
    (``mango_data.dtypes``) are refused."""
    pa, _ = pyarrow_modules()
    if col.null_count:
        raise MangoError(f"{where}: column {key!r} holds nulls")
    t = col.type
    if pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        n = width or 1
        fixed = pa.types.is_fixed_size_list(t)
        ok = t.list_size == n if fixed else bool(np.all(np.diff(col.offsets.to_numpy()) == n))
        if not ok:
            raise MangoError(f"{where}: column {key!r} does not hold {n} value(s) a row, as info.json says")
        values = col.flatten()
        if values.null_count:
            raise MangoError(f"{where}: column {key!r} holds nulls")
        shape = (len(col), n) if width else (len(col),)
    else:
        if width not in (None, 1):
            raise MangoError(f"{where}: column {key!r} is {t}, not lists of {width} values")
        values, shape = col, (len(col),) if width is None else (len(col), 1)
    check_dtype(values.type, key, where, role)  # before the values are turned into numpy
    out = values.to_numpy(zero_copy_only=False).reshape(shape)
    check_finite(out, key, where)  # on the stored values, before any cast
    return out.astype(dtype, copy=False)
