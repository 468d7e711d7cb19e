"""Training the aggregation decoder (``model.aggregation``) on the query cache.

``module`` (the Lightning module and the cache's data module), ``command``
(``tempens train-agg``), ``frames`` (the base run on the M frames on the fly, from records)
and ``bench`` (``tempens bench-agg``).
"""
