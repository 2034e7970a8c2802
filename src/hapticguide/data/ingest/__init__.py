"""Ingest: MCAP session logs -> typed streams -> synchronized 4 Hz tables (data/README.md)."""
