"""Pipeline layer: the stage functions DVC runs, and their MLflow tracking."""
