"""DVC stage ``sync``: raw MCAP sessions -> data/synced/<participant>/<session>.parquet."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["sync"]))
