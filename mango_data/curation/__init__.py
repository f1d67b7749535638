"""Curation: new datasets and views made from existing Mango datasets.

- ``curate``: split, subsample, filter and merge by whole episodes, written through ``mango_data.format.writer``.
- ``export``: a dataset (or some of its episodes) as an MCAP file that Foxglove shows.
- ``dp_export``: a multi-entity dataset as RoboFactory's per-agent Diffusion Policy zarrs (zarr format 2).
- ``summary`` (``mango-data inspect``) and ``plots`` (``mango-data plot``): looking at a dataset.
"""
