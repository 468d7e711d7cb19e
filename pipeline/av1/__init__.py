"""Argoverse 1 motion forecasting: the format (``schema``) and its reader (``reader``)."""
