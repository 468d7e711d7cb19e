"""Model ensembling (the paper's Table VII): R base instances, their caches, read as one.

``members`` (each base's name and cache root, options forwarded to the per-model command),
``train_bases`` (``tempens train-bases``), ``cache_ensemble`` (``tempens cache-ensemble``),
``cache`` (the R aligned caches read as one ensemble) and ``dataset`` (its training samples).
"""
