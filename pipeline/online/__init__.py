"""The online predictor (``model.online``) on scenario records.

``scenes`` (frames from records, the synthetic dense scene), ``replay`` (``tempens replay``)
and ``bench`` (``tempens bench-online``).
"""
