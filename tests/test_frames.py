"""Compressed camera frames (sculptbot/interfaces/frames.py): lossless depth and colour decode bit for bit,
JPEG colour nearly, every damaged or inconsistent field is named, and a camera with a codec publishes them."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sculptbot.interfaces import CameraFrame, CompressedCameraFrame, Tick
from sculptbot.interfaces.frames import FrameCodecError, compress_frame, decompress_frame
from sculptbot.runtime.messages import decode, encode
from sculptbot.runtime.service import Harness
from services.camera.service import CameraService, parse_compression
from services.world import render, scene

_PARTICLES, _SPACING = scene.cylinder_particles(4000)
STATE = scene.SceneState(particles=_PARTICLES, particle_radius=_SPACING / 2)
CAM = scene.default_camera("cam1")


@pytest.fixture(scope="module")
def frame():
    color, depth = render.render(STATE, CAM, seed=3)
    return CameraFrame(camera="cam1", frame=4, capture_ns=99, intrinsics=CAM.intrinsics, color=color,
                       depth_mm=depth, serial="sim-cam1")


@pytest.mark.parametrize("depth_codec", ["zstd", "png"])
@pytest.mark.parametrize("color_codec", ["zstd", "jpeg"])
def test_round_trip_through_the_wire(frame, depth_codec, color_codec):
    msg = compress_frame(frame, depth_codec, color_codec, quality=90)
    wire = encode(msg)
    assert len(wire) < 0.6 * len(encode(frame))
    back = decompress_frame(decode(wire, expect=CompressedCameraFrame))
    np.testing.assert_array_equal(back.depth_mm, frame.depth_mm)          # depth is always lossless
    assert back.depth_mm.dtype == np.uint16 and back.color.dtype == np.uint8
    if color_codec == "zstd":
        np.testing.assert_array_equal(back.color, frame.color)
    else:
        assert np.abs(back.color.astype(int) - frame.color).mean() < 3.0
    assert (back.camera, back.frame, back.capture_ns, back.serial, back.intrinsics) == \
        (frame.camera, frame.frame, frame.capture_ns, frame.serial, frame.intrinsics)
    again = decompress_frame(decode(wire, expect=CompressedCameraFrame))   # a replay decodes the same pixels
    assert again.color.tobytes() == back.color.tobytes()


@pytest.mark.parametrize("codecs, change, match", [
    (("zstd", "jpeg"), dict(depth_codec="lzw"), "depth codec 'lzw'"),
    (("zstd", "jpeg"), dict(color_codec="webp"), "colour codec 'webp'"),
    (("zstd", "jpeg"), dict(depth=b"garbage, not zstd"), "depth: the zstd bytes do not decompress"),
    (("zstd", "jpeg"), dict(width=320), "colour: a 640x480 JPEG, the message says 320x480"),
    (("zstd", "zstd"), dict(height=960), "colour: the zstd frame holds 921600 bytes, the frame's size needs 1843200"),
    (("zstd", "zstd"), dict(height=240), "colour: the zstd frame holds 921600 bytes, the frame's size needs 460800"),
    (("zstd", "jpeg"), dict(color=b"not a jpeg"), "colour: not a readable JPEG"),
])
def test_a_damaged_or_inconsistent_frame_is_refused_by_name(frame, codecs, change, match):
    msg = dataclasses.replace(compress_frame(frame, *codecs), **change)
    with pytest.raises(FrameCodecError, match=match):
        decompress_frame(msg)


def test_a_png_of_another_size_is_refused_before_its_pixels_are_decoded(frame):
    small = dataclasses.replace(frame, color=frame.color[:240, :320], depth_mm=frame.depth_mm[:240, :320])
    msg = dataclasses.replace(compress_frame(frame, "png", "jpeg"), depth=compress_frame(small, "png", "jpeg").depth)
    with pytest.raises(FrameCodecError, match="depth: a 320x240 PNG, the message says 640x480"):
        decompress_frame(msg)


def test_a_camera_with_a_codec_publishes_compressed_frames():
    service = CameraService.from_config_dict({"name": "cam1", "trigger": True, "compression": "png+jpeg",
                                              "jpeg_quality": 80})
    h = Harness(service, responders={"world/render": lambda req: render.frame_for(STATE, req, capture_ns=1)})
    assert service.outputs["compressed"].topic == "camera/cam1/compressed" and "frames" not in service.outputs
    (name, msg), = h.send("trigger", Tick(count=2, value=0.0), at_ns=7)
    assert name == "compressed" and isinstance(msg, CompressedCameraFrame)
    assert (msg.depth_codec, msg.color_codec, msg.frame, msg.capture_ns) == ("png", "jpeg", 2, 7)
    assert decompress_frame(msg).depth_mm.shape == (480, 640)


@pytest.mark.parametrize("text, match", [("zstd", "expected DEPTH\\+COLOUR"), ("jpeg+zstd", "DEPTH one of"),
                                          ("zstd+gif", "COLOUR one of")])
def test_a_bad_compression_setting_is_named(text, match):
    with pytest.raises(ValueError, match=match):
        parse_compression(text, 90)
    with pytest.raises(ValueError, match="jpeg_quality"):
        parse_compression("zstd+jpeg", 0)
    assert parse_compression("", 90) is None and parse_compression("zstd+jpeg", 90) == ("zstd", "jpeg")
