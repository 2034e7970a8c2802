"""DVC stage ``track``: the MLflow store gets what it lacks of this workspace, on every
``dvc repro`` (``hapticguide track -h``)."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["track", *sys.argv[1:]]))
