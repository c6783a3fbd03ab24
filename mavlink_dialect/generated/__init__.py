"""mavgen output for skein.xml; regenerate with ``python -m mavlink_dialect.generate``, never edit."""
