"""Model ensembling: K base instances trained and cached as independent Dask tasks.

``members`` (each base's name and cache root, options forwarded to the per-model command),
``train_bases`` (``tempens train-bases``) and ``cache_ensemble`` (``tempens cache-ensemble``).
Reading the K caches as one ensemble is ``pipeline.cache.ensemble``.
"""
