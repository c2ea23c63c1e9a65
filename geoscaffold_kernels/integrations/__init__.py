"""Integrations of GeoScaffold pruning into model libraries (each imported on demand)."""
