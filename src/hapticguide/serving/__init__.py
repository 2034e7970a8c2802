"""Serving layer: trained models on live or recorded streams.

Predictor, live sync, replay, export. It imports no pipeline module, so it runs without
dvc and mlflow (``pip install hapticguide[serve]``).
"""
