"""Study v3's analysis: each TempEns arm against its latest-only control, by seed,
over every scored agent, with intervals that resample scenarios (``docs/repro-v3.md``)."""
