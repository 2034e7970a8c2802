"""Data layer: raw recordings to model-ready windows.

Ingest (MCAP to the 4 Hz grid), windows, folds, normalizers, model inputs and the file
formats they are stored in.
"""
