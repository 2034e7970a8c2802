"""DVC stage ``train@<protocol>``: the residual GRU of every variant on every fold of a protocol."""

import sys

from hapticguide.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))
