"""DVC stage ``ridge@<protocol>``: the ridge reference of every variant (``hapticguide -h``)."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["ridge", *sys.argv[1:]]))
