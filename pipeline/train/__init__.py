"""Training the QCNet base with Lightning on the shards.

``command`` (``tempens train-base``), ``module`` (the Lightning module), ``data`` (the window
data module and its sampler) and ``memory`` (resident-memory monitoring). Its benchmark,
``tempens bench-model``, is ``pipeline.bench.model``.
"""
