"""DVC stage ``adapt@<variant>``: few-shot adaptation to held-out participants
(``hapticguide adapt -h``)."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["adapt", *sys.argv[1:]]))
