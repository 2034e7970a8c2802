"""DVC stage ``latents@<protocol>``: every fold of one protocol (``hapticguide latents -h``)."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["latents", *sys.argv[1:]]))
