"""DVC stage ``baselines@<protocol>``: every fold of one protocol (``hapticguide baselines -h``)."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["baselines", *sys.argv[1:]]))
