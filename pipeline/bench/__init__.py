"""The benchmarks and the GPU check, one command per module, on one shared harness.

``harness`` (clocks and repeat loops, memory peaks, host facts, the shared fixtures, the JSON
under ``<data>/bench/``), ``shards`` (``tempens bench-shards``), ``model``
(``tempens bench-model``), ``cache`` (``tempens bench-cache``), ``agg``
(``tempens bench-agg``), ``online`` (``tempens bench-online``) and ``gpu_check``
(``tempens gpu-check``, which reuses the other benchmarks' functions).
"""
