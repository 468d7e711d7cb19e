"""Learning-based aggregation: a QCNet-style decoder over the M frames' cached mode queries.

``decoder`` (the model), ``losses`` (the base's loss on cached ground truth), ``module`` (the
Lightning module and the cache's data module), ``checkpoint`` (trained decoders and their
provenance), ``command`` (``tempens train-agg``), ``frames`` (the base run on the M frames on
the fly) and ``bench`` (``tempens bench-agg``).
"""
