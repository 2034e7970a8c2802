"""Depth frames: decode ``Image``/``CompressedImage`` and shrink them to the VAE input size.

Downsampling averages only valid pixels: each output pixel is the mean of the valid (> 0)
input pixels it covers, and is invalid (0) when fewer than ``MIN_VALID`` of them are
valid. Plain area averaging would blend the 0 of invalid pixels into depth and invent
surfaces half way between the person and nothing.
"""

from __future__ import annotations

import struct
from typing import Any

import cv2
import numpy as np

MIN_VALID = 0.5
SUPPORTED_ENCODINGS = ("16UC1 (mm)", "mono16 (mm)", "32FC1 (m)",
                       "compressedDepth PNG (16UC1 or 32FC1)")


class DepthFormatError(ValueError):
    """An image the pipeline cannot read as depth."""


def image_to_mm(msg: Any) -> np.ndarray:
    """``sensor_msgs/Image`` -> (H, W) float32 millimetres, 0 = invalid."""
    enc = msg.encoding.lower()
    data = bytes(msg.data)
    big = bool(msg.is_bigendian)
    if enc in ("16uc1", "mono16"):
        img = np.frombuffer(data, ">u2" if big else "<u2")
        img = img.reshape(msg.height, msg.step // 2)[:, : msg.width].astype(np.float32)
    elif enc == "32fc1":
        img = np.frombuffer(data, ">f4" if big else "<f4")
        img = img.reshape(msg.height, msg.step // 4)[:, : msg.width] * np.float32(1000)
    else:
        raise DepthFormatError(f"depth image encoding {msg.encoding!r} is not supported; "
                               f"supported: {list(SUPPORTED_ENCODINGS)}")
    return np.where(np.isfinite(img) & (img > 0), img, 0).astype(np.float32)


def compressed_to_mm(msg: Any) -> np.ndarray:
    """``CompressedImage`` in image_transport's ``compressedDepth`` PNG format -> mm."""
    fmt = msg.format.lower()
    if "compresseddepth" not in fmt or "png" not in fmt:
        raise DepthFormatError(f"compressed depth format {msg.format!r} is not supported; "
                               f"supported: {list(SUPPORTED_ENCODINGS)}")
    data = bytes(msg.data)
    # 12-byte ConfigHeader: int32 format, float32 depthQuantA, float32 depthQuantB
    _, quant_a, quant_b = struct.unpack("<iff", data[:12])
    img = cv2.imdecode(np.frombuffer(data[12:], np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DepthFormatError("compressedDepth payload is not a decodable PNG")
    if fmt.startswith("32fc1"):
        q = img.astype(np.float32)
        with np.errstate(divide="ignore"):
            m = np.where(q > 0, quant_a / (q - quant_b), 0)
        return np.where(np.isfinite(m) & (m > 0), m * 1000, 0).astype(np.float32)
    return img.astype(np.float32)


def to_mm(msg_type: str, msg: Any) -> np.ndarray:
    if msg_type.endswith("CompressedImage"):
        return compressed_to_mm(msg)
    return image_to_mm(msg)


def downsample(mm: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float mm -> ``size`` = (width, height) uint16 mm averaging valid pixels only."""
    valid = (mm > 0).astype(np.float32)
    total = cv2.resize(mm * valid, size, interpolation=cv2.INTER_AREA)
    share = cv2.resize(valid, size, interpolation=cv2.INTER_AREA)
    out = np.where(share >= MIN_VALID, total / np.maximum(share, 1e-6), 0)
    return np.clip(np.rint(out), 0, 65535).astype(np.uint16)
