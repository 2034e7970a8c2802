"""Depth frames: decode ``Image``/``CompressedImage`` and shrink them to the VAE input size.

Downsampling averages only valid pixels: each output pixel is the mean of the valid (> 0)
input pixels it covers, and is invalid (0) when fewer than ``MIN_VALID`` of them are
valid. Plain area averaging would blend the 0 of invalid pixels into depth and invent
surfaces half way between the person and nothing.

A session's frames go through one :class:`Downsampler`, which keeps its full-size scratch
images from frame to frame: allocating them afresh (megabytes per VGA frame) cost more
than the arithmetic, because new memory is page-faulted in on first touch.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

MIN_VALID = 0.5
_BATCH = 256  # frames divided at once (see Downsampler)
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
    """``sensor_msgs/Image`` -> (H, W) millimetres, 0 = invalid.

    16UC1 / mono16 come back as a uint16 view of the message bytes (no copy: the
    :class:`Downsampler` converts them into its scratch image), 32FC1 as float32.
    """
    enc = msg.encoding.lower()
    big = bool(msg.is_bigendian)
    if enc in ("16uc1", "mono16"):
        img = np.frombuffer(msg.data, ">u2" if big else "<u2")
        return img.reshape(msg.height, msg.step // 2)[:, : msg.width]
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
    """(H, W) millimetres of a depth message (uint16 or float32, 0 = invalid)."""
    if msg_type.endswith("CompressedImage"):
        return compressed_to_mm(msg)
    return image_to_mm(msg)


class Downsampler:
    """(H, W) mm frames -> ``size`` = (width, height) uint16 mm, averaging valid pixels only.

    :meth:`add` reduces each frame to two small images, the area means of the depth and
    of the validity mask (OpenCV's area resize), and divides them for ``_BATCH`` frames at
    once, since per frame those few small-array operations cost more in Python than the
    resizes. The full-size scratch images are kept between frames (see the module
    docstring).

    When a frame is uint16 and ``size`` tiles it in whole blocks of ``area`` pixels, the
    valid share comes from a uint16 mask instead of a float one, at a third of the memory
    traffic, with the same result bit for bit: the mask is ``area`` where valid, so its
    block mean is exactly the count ``n`` of valid pixels; and OpenCV's area mean of a
    whole block of a 0/1 float mask is its (exact) sum times ``1.f / area``, which is
    ``n * float32(1 / area)``.
    """

    def __init__(self, size: tuple[int, int]):
        self.size = size
        self._scratch: dict[str, np.ndarray] = {}
        self._totals: list[np.ndarray] = []  # per frame: area mean of mm (invalid add 0)
        self._shares: list[np.ndarray] = []  # per frame: area mean of the validity mask
        self._done: list[np.ndarray] = []  # (k, height, width) uint16 mm, divided already

    def _buffer(self, name: str, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        buf = self._scratch.get(name)
        if buf is None or buf.shape != shape:
            buf = self._scratch[name] = np.empty(shape, dtype)
        return buf

    def _block_area(self, shape: tuple[int, ...]) -> int:
        """Pixels per output pixel if ``size`` tiles ``shape`` in whole blocks, else 0.

        Also 0 above 4096 pixels, where ``area * n`` could pass 2**24 and the float block
        sum of the mask would no longer be exact.
        """
        (w_out, h_out), (h, w) = self.size, shape
        if h % h_out or w % w_out:
            return 0
        area = (h // h_out) * (w // w_out)
        return area if area <= 4096 else 0

    def add(self, mm: np.ndarray) -> None:
        """Reduce one (H, W) frame of mm (uint16 or float, 0 = invalid)."""
        frame = mm
        if mm.dtype.kind != "f":
            frame = self._buffer("frame", mm.shape, np.float32)
        area = self._block_area(mm.shape)
        if mm.dtype == np.uint16 and area:  # native byte order only: OpenCV reads it raw
            mask = self._buffer("mask", mm.shape, np.uint16)
            cv2.threshold(mm, 0, area, cv2.THRESH_BINARY, dst=mask)  # area where > 0
            np.copyto(frame, mm)  # right after the mask, while mm is still in cache
            count = cv2.resize(mask, self.size, interpolation=cv2.INTER_AREA)
            share = count.astype(np.float32) * (np.float32(1) / np.float32(area))
        else:
            if frame is not mm:
                np.copyto(frame, mm)  # integer mm: exact in float32 up to 2**24
            valid = self._buffer("valid", mm.shape, np.float32)
            np.greater(frame, 0, out=valid)  # 1 where > 0, else 0
            share = cv2.resize(valid, self.size, interpolation=cv2.INTER_AREA)
        self._totals.append(cv2.resize(frame, self.size, interpolation=cv2.INTER_AREA))
        self._shares.append(share)
        if len(self._totals) == _BATCH:
            self._divide()

    def _divide(self) -> None:
        """Mean of the valid pixels, for the frames added since the last call."""
        total, share = np.stack(self._totals), np.stack(self._shares)
        out = np.where(share >= MIN_VALID, total / np.maximum(share, 1e-6), 0)
        self._done.append(np.clip(np.rint(out), 0, 65535).astype(np.uint16))
        self._totals, self._shares = [], []

    def frames(self) -> np.ndarray:
        """(n, height, width) uint16 mm of the frames added, in order."""
        if self._totals:
            self._divide()
        if not self._done:
            return np.zeros((0, self.size[1], self.size[0]), np.uint16)
        return np.concatenate(self._done)


def downsample(mm: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """One (H, W) frame of mm -> ``size`` = (width, height) uint16 mm (see Downsampler)."""
    one = Downsampler(size)
    one.add(mm)
    return one.frames()[0]
