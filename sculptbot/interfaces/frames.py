"""Compressed camera frames, for links between machines: the message and its two codecs.

Four 640x480 RGB-D cameras at 30 Hz send about 184 MB/s as raw CameraFrames, more than a 1 GbE link carries.
A camera configured with a codec (services/camera/service.py) publishes a CompressedCameraFrame on
"camera/<name>/compressed" instead; fusion decodes it back to the CameraFrame it fuses. The codecs:

- depth: "zstd" (the uint16 image's bytes, zstd level 1) or "png" (16-bit greyscale PNG): both lossless, the
  decoded depth is the camera's, bit for bit;
- colour: "zstd" (lossless) or "jpeg" (lossy, `quality` 1-95; what it costs fusion is measured in
  BENCHMARKS.md, "Camera frames").

The message carries the codec names, the image size and the compressed bytes, so a recording holds exactly
what travelled and its replay decodes the same images (zstd and PNG are lossless; a JPEG decodes to the same
pixels with the same Pillow build). Decoding refuses, with a FrameCodecError naming the field, a codec it does
not know, bytes that do not decode, and an image of another size than the message says.
"""
from __future__ import annotations

import io

import numpy as np

from sculptbot.interfaces.world import CameraFrame, CameraIntrinsics
from sculptbot.runtime.messages import INT64, Message, bounded, message, text

__all__ = ["CompressedCameraFrame", "FrameCodecError", "compress_frame", "decompress_frame", "DEPTH_CODECS",
           "COLOR_CODECS"]

DEPTH_CODECS = ("zstd", "png")
COLOR_CODECS = ("zstd", "jpeg")
ZSTD_LEVEL = 1      # depth and colour: level 1 is within a few % of level 3's size here, at twice the speed


class FrameCodecError(ValueError):
    pass


@message("sculptbot.CompressedCameraFrame", 1)
class CompressedCameraFrame(Message):
    """A CameraFrame with its images compressed (see the module docstring); the other fields as CameraFrame's."""
    camera: str = text(64)
    frame: int = bounded(*INT64)
    capture_ns: int = bounded(*INT64)
    intrinsics: CameraIntrinsics
    width: int = bounded(1, 4096)
    height: int = bounded(1, 4096)
    color_codec: str = text(16)
    depth_codec: str = text(16)
    color: bytes = b""
    depth: bytes = b""
    depth_scale_m: float = bounded(0.0, 1.0, default=0.001)
    serial: str = text(64, default="")


def compress_frame(frame: CameraFrame, depth_codec: str = "zstd", color_codec: str = "jpeg",
                   quality: int = 90) -> CompressedCameraFrame:
    if depth_codec not in DEPTH_CODECS:
        raise FrameCodecError(f"depth codec must be one of {DEPTH_CODECS}, got {depth_codec!r}")
    if color_codec not in COLOR_CODECS:
        raise FrameCodecError(f"colour codec must be one of {COLOR_CODECS}, got {color_codec!r}")
    if not 1 <= quality <= 95:
        raise FrameCodecError(f"JPEG quality must be in 1..95, got {quality}")
    h, w = frame.depth_mm.shape
    return CompressedCameraFrame(camera=frame.camera, frame=frame.frame, capture_ns=frame.capture_ns,
                                 intrinsics=frame.intrinsics, width=w, height=h, color_codec=color_codec,
                                 color=_encode_color(frame.color, color_codec, quality), depth_codec=depth_codec,
                                 depth=_encode_depth(frame.depth_mm, depth_codec),
                                 depth_scale_m=frame.depth_scale_m, serial=frame.serial)


def decompress_frame(msg: CompressedCameraFrame) -> CameraFrame:
    h, w = msg.height, msg.width
    color = _decode_color(msg.color, msg.color_codec, h, w)
    depth = _decode_depth(msg.depth, msg.depth_codec, h, w)
    return CameraFrame(camera=msg.camera, frame=msg.frame, capture_ns=msg.capture_ns, intrinsics=msg.intrinsics,
                       color=color, depth_mm=depth, depth_scale_m=msg.depth_scale_m, serial=msg.serial)


# -------------------------------------------------------------------------------------------- codecs
def _encode_depth(depth: np.ndarray, codec: str) -> bytes:
    d = np.ascontiguousarray(depth, dtype="<u2")
    if codec == "zstd":
        import zstandard
        return zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(d.tobytes())
    from PIL import Image
    out = io.BytesIO()
    Image.fromarray(d).save(out, format="PNG", compress_level=1)
    return out.getvalue()


def _encode_color(color: np.ndarray, codec: str, quality: int) -> bytes:
    c = np.ascontiguousarray(color, dtype=np.uint8)
    if codec == "zstd":
        import zstandard
        return zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(c.tobytes())
    from PIL import Image
    out = io.BytesIO()
    Image.fromarray(c).save(out, format="JPEG", quality=quality)
    return out.getvalue()


def _decode_depth(data: bytes, codec: str, h: int, w: int) -> np.ndarray:
    if codec == "zstd":
        raw = _unzstd(data, h * w * 2, "depth")
        return np.frombuffer(raw, dtype="<u2").reshape(h, w).astype(np.uint16)
    if codec == "png":
        img = _open_image(data, "depth", "PNG", h, w)
        if img.mode not in ("I;16", "I"):
            raise FrameCodecError(f"depth: a PNG of mode {img.mode}, expected 16-bit greyscale")
        return np.asarray(img, dtype=np.uint16).reshape(h, w)
    raise FrameCodecError(f"depth codec {codec!r} is not one of {DEPTH_CODECS}")


def _decode_color(data: bytes, codec: str, h: int, w: int) -> np.ndarray:
    if codec == "zstd":
        return np.frombuffer(_unzstd(data, h * w * 3, "colour"), dtype=np.uint8).reshape(h, w, 3).copy()
    if codec == "jpeg":
        img = _open_image(data, "colour", "JPEG", h, w)
        return np.asarray(img.convert("RGB"), dtype=np.uint8)
    raise FrameCodecError(f"colour codec {codec!r} is not one of {COLOR_CODECS}")


def _unzstd(data: bytes, size: int, what: str) -> bytes:
    import zstandard
    try:
        # The frame header declares its size; checked first, so a forged one cannot make us allocate it.
        declared = zstandard.frame_content_size(data)
        if declared not in (-1, size):
            raise FrameCodecError(f"{what}: the zstd frame holds {declared} bytes, the frame's size needs {size}")
        raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    except zstandard.ZstdError as exc:
        raise FrameCodecError(f"{what}: the zstd bytes do not decompress ({exc})") from None
    if len(raw) != size:
        raise FrameCodecError(f"{what}: decompressed to {len(raw)} bytes, the frame's size needs {size}")
    return raw


def _open_image(data: bytes, what: str, fmt: str, h: int, w: int):
    from PIL import Image, UnidentifiedImageError
    try:
        img = Image.open(io.BytesIO(data), formats=[fmt])
        if img.size != (w, h):   # checked before the pixels are decoded
            raise FrameCodecError(f"{what}: a {img.size[0]}x{img.size[1]} {fmt}, the message says {w}x{h}")
        img.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        if isinstance(exc, FrameCodecError):
            raise
        raise FrameCodecError(f"{what}: not a readable {fmt} ({exc})") from None
    return img
