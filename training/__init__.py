"""Offline training of Decision Transformers on corridor datasets (not built yet)."""
