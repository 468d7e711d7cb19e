"""Training the QCNet base with Lightning on the shards.

``command`` (``tempens train-base``), ``module`` (the Lightning module), ``data`` (the window
data module and its sampler), ``memory`` (resident-memory monitoring) and ``bench``
(``tempens bench-model``).
"""
