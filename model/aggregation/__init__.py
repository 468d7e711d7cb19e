"""Learning-based aggregation: a QCNet-style decoder over the M frames' cached mode queries.

``batch`` (``CacheBatch``, the decoder's batched inputs), ``decoder`` (the model), ``losses``
(the base's loss on cached ground truth) and ``checkpoint`` (trained decoders and their
provenance). Training, ``tempens train-agg`` and ``bench-agg`` are in ``pipeline.aggregation``.
"""
