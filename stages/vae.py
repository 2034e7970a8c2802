"""DVC stage ``vae@<protocol>``: every fold of one protocol (``hapticguide vae -h``)."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["vae", *sys.argv[1:]]))
