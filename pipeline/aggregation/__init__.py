"""Training the aggregation decoder (``model.aggregation``) on the query cache.

``module`` (the Lightning module and the cache's data module), ``command``
(``tempens train-agg``) and ``frames`` (the base run on the M frames on the fly, from
records). Its benchmark, ``tempens bench-agg``, is ``pipeline.bench.agg``.
"""
