"""Depth frames: decode ``Image``/``CompressedImage`` and shrink them to the VAE input size.

Downsampling averages only valid pixels: each output pixel is the mean of the valid (> 0)
input pixels it covers, and is invalid (0) when fewer than ``MIN_VALID`` of them are
valid. Plain area averaging would blend the 0 of invalid pixels into depth and invent
surfaces half way between the person and nothing.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

MIN_VALID = 0.5
SUPPORTED_ENCODINGS = ("16UC1 (mm)", "mono16 (mm)", "32FC1 (m)",
                       "compressedDepth PNG (16UC1 or 32FC1)")


class DepthFormatError(ValueError):
    """An image the pipeline cannot read as depth."""


@dataclass
class DepthMessage:
    """The fields of ``Image`` / ``CompressedImage`` the pipeline needs, without copies."""

    stamp_ns: int
    encoding: str  # Image.encoding, or CompressedImage.format
    data: memoryview  # pixel bytes (Image) or the compressed payload
    height: int = 0
    width: int = 0
    is_bigendian: int = 0
    step: int = 0


class _Cdr:
    """Minimal little/big-endian CDR cursor (alignment relative to the payload start)."""

    def __init__(self, raw: bytes):
        if len(raw) < 4 or raw[1] not in (0, 1):
            raise DepthFormatError("missing or unknown CDR encapsulation header")
        self.buf, self.pos, self.e = memoryview(raw)[4:], 0, "<" if raw[1] == 1 else ">"

    def u32(self) -> int:
        self.pos = (self.pos + 3) // 4 * 4
        (v,) = struct.unpack_from(self.e + "I", self.buf, self.pos)
        self.pos += 4
        return v

    def u8(self) -> int:
        v = self.buf[self.pos]
        self.pos += 1
        return v

    def string(self) -> str:
        n = self.u32()
        s = bytes(self.buf[self.pos:self.pos + n]).rstrip(b"\0").decode()
        self.pos += n
        return s

    def blob(self) -> memoryview:
        n = self.u32()
        if self.pos + n > len(self.buf):
            raise DepthFormatError("image data shorter than its declared length")
        b = self.buf[self.pos:self.pos + n]
        self.pos += n
        return b


def parse_depth_cdr(msg_type: str, raw: bytes) -> DepthMessage:
    """Decode a CDR ``Image`` or ``CompressedImage`` (header stamp, geometry, pixel bytes)."""
    c = _Cdr(raw)
    sec, nsec = c.u32(), c.u32()
    if sec >= 2**31:
        sec -= 2**32
    c.string()  # frame_id
    stamp = sec * 1_000_000_000 + nsec
    if msg_type.endswith("CompressedImage"):
        fmt = c.string()
        return DepthMessage(stamp, fmt, c.blob())
    h, w = c.u32(), c.u32()
    enc = c.string()
    big = c.u8()
    step = c.u32()
    return DepthMessage(stamp, enc, c.blob(), h, w, big, step)


def image_to_mm(msg: DepthMessage) -> np.ndarray:
    """``sensor_msgs/Image`` -> (H, W) float32 millimetres, 0 = invalid."""
    enc = msg.encoding.lower()
    big = bool(msg.is_bigendian)
    if enc in ("16uc1", "mono16"):
        img = np.frombuffer(msg.data, ">u2" if big else "<u2")
        return img.reshape(msg.height, msg.step // 2)[:, : msg.width].astype(np.float32)
    if enc == "32fc1":
        img = np.frombuffer(msg.data, ">f4" if big else "<f4")
        img = img.reshape(msg.height, msg.step // 4)[:, : msg.width] * np.float32(1000)
        return np.where(np.isfinite(img) & (img > 0), img, 0).astype(np.float32)
    raise DepthFormatError(f"depth image encoding {msg.encoding!r} is not supported; "
                           f"supported: {list(SUPPORTED_ENCODINGS)}")


def compressed_to_mm(msg: DepthMessage) -> np.ndarray:
    """``CompressedImage`` in image_transport's ``compressedDepth`` PNG format -> mm."""
    fmt = msg.encoding.lower()
    if "compresseddepth" not in fmt or "png" not in fmt:
        raise DepthFormatError(f"compressed depth format {msg.encoding!r} is not supported; "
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


def to_mm(msg_type: str, msg: DepthMessage) -> np.ndarray:
    if msg_type.endswith("CompressedImage"):
        return compressed_to_mm(msg)
    return image_to_mm(msg)


def downsample(mm: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float mm -> ``size`` = (width, height) uint16 mm averaging valid pixels only."""
    valid = (mm > 0).astype(np.float32)
    total = cv2.resize(mm, size, interpolation=cv2.INTER_AREA)  # invalid pixels add 0
    share = cv2.resize(valid, size, interpolation=cv2.INTER_AREA)
    out = np.where(share >= MIN_VALID, total / np.maximum(share, 1e-6), 0)
    return np.clip(np.rint(out), 0, 65535).astype(np.uint16)
