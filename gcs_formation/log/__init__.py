"""Flight records, their summary metrics, MCAP logs (schemas, writer, reader) and review.

Imports the scenario layer and `mavlink_dialect.frames`; nothing of the station or the bus."""
