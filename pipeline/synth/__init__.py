"""The synthetic AV2 world: procedural roads and traffic written in AV2's file format.

``roads`` builds the road network and lane graph, ``traffic`` simulates the agents, ``tracks``
turns true states into AV2 tracks, ``mapfile`` writes the map archive, ``scenario`` ties one
scenario together, ``writer`` puts it on disk, ``command`` and ``report`` are the CLI stages.
``av1`` writes the same traffic in Argoverse 1's format (``tempens synth --format av1``).
"""
