"""The online predictor (``model.online``) on scenario records.

``scenes`` (frames from records, the synthetic dense scene) and ``replay``
(``tempens replay``). Its benchmark, ``tempens bench-online``, is ``pipeline.bench.online``.
"""
