"""DVC stage ``simulate``: params ``sim`` -> data/raw/sim/<participant>/<session>.mcap."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["simulate"]))
