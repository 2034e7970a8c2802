"""What a test can check of a figure: it decodes, and its data were drawn."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

#: a hue counts as drawn when at least this share of the pixels has it, saturated
MIN_SHARE = 2e-4


def drawn_hues(path: Path | str) -> int:
    """How many distinct hues (of 18 bins) the saturated pixels of a PNG hold: the data's
    lines, markers and bands. Axes, text and grid are grey, so an empty frame has none."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"{path}: not a decodable image"
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    colored = (hsv[..., 1] > 80) & (hsv[..., 2] > 40)
    counts = np.bincount(hsv[..., 0][colored] // 10, minlength=18)
    return int((counts >= MIN_SHARE * colored.size).sum())


def assert_drawn(path: Path | str, hues: int) -> None:
    """The figure at ``path`` shows at least ``hues`` differently coloured data series."""
    got = drawn_hues(path)
    assert got >= hues, f"{path}: {got} coloured series drawn, expected at least {hues}"
