"""``relief analyze`` and ``relief render`` (filled in by the foundation work)."""
