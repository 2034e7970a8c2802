"""DVC stage ``calibrate``: the simulator's model-free calibration figures
(``hapticguide calibrate -h``)."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["calibrate", *sys.argv[1:]]))
