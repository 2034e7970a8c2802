"""DVC stage ``windows``: synced sessions -> window shards, data/folds.json, data/norm/."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["windows"]))
