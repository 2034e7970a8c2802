"""DVC stage ``evaluate``: test metrics of every prediction file on its MLflow runs
(``hapticguide evaluate -h``)."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["evaluate", *sys.argv[1:]]))
