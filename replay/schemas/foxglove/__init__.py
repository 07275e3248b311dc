"""Vendored Foxglove JSON schemas (data files; see README.md and LICENSE here)."""
