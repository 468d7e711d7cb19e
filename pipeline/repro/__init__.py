"""The reproduction study (``tempens repro``, ``make repro``): its profiles, its stages and
its report. The protocol is ``docs/repro.md``."""
