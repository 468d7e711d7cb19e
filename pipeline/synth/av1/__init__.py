"""The synthetic world written in Argoverse 1's format (``pipeline.av1.schema``).

The traffic is the AV2 world's (``pipeline.synth.traffic``); what differs is the map and the
window. ``city`` lays out each city's one road network (a grid of the AV2 generator's road
layouts) and writes its map files, ``sequence`` simulates a sequence on one tile of a city and
cuts its 5 s window, ``writer`` puts both on disk (the Dask batch task).
"""
