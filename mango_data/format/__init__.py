"""The Mango shard format: what a dataset is on disk, and the one place that reads, writes and checks it.

- ``spec``: names, chunking, codecs and hashing of format v1/v2 (docs/format.md); ``codecs``: bounded zstd decoding.
- ``manifest``: reading ``manifest.json`` and checking its structure; ``reader``: ``Dataset`` and ``open_dataset``.
- ``derived``: the arrays and stats derived from the stored ones; ``writer``: the one module through which every
  dataset's shards are written; ``staging``: builds and ``--resume``; ``publish``: creating or replacing a dataset.
- ``validate`` (``deep`` for ``--deep``): checking a dataset; ``lock``: pinning datasets in ``mango.lock``.

Allowed imports: ``mango_data.errors``, ``files``, ``numbers``, ``relabel`` and ``factorization``; never a source, a
converter, curation or the simulators.
"""
