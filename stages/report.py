"""DVC stage ``report``: tables, ablation, horizon curves, figures (``hapticguide report -h``)."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["report", *sys.argv[1:]]))
