"""Ingest: MCAP session logs -> typed streams -> synchronized 4 Hz tables (design §2, §5)."""
