"""Flax model definitions (apply functions take explicit params)."""
