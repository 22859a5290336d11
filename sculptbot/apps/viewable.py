"""Viewable recordings: the bridge's Foxglove channels (services/viewer/) written into MCAP, live beside the
exact msgpack channels (`record --viewable`) or exported from a recording (`recordings export --foxglove`).

Camera poses come from fusion's answer on "fusion/calibration" when the recording holds one (a viewer or a
viewable recorder asked); otherwise from the calibration file named in the recorded fusion's config.
"""
from __future__ import annotations

import os

import numpy as np

from sculptbot.runtime.bus import INFO
from sculptbot.runtime.messages import MessageError, decode
from sculptbot.runtime.recordings import MESSAGE_ENCODING, PART_SUFFIX, RecordingReader, RecordingWriter


def poses_from_fusion_info(payload: bytes):
    """CameraPoses from a recorded fusion ServiceInfo's config (inline poses, or its calibration file)."""
    from sculptbot.interfaces import CameraPoses, ServiceInfo
    from services.fusion import calibrate
    try:
        info = decode(payload, expect=ServiceInfo)
    except MessageError:
        return None
    if info.kind != "fusion":
        return None
    config = info.config or {}
    poses = config.get("poses")
    if not poses and config.get("calibration") and os.path.exists(config["calibration"]):
        poses = {k: v.tolist() for k, v in calibrate.load(config["calibration"]).items()}
    if not poses:
        return None
    cams = sorted(poses)
    return CameraPoses(cameras=cams, poses=np.array([np.asarray(poses[c], float).reshape(4, 4) for c in cams]),
                       source=config.get("calibration", "inline poses"))


class Viewable:
    """The recorder's `derive` hook (sculptbot/runtime/recorder.py) and the exporter's converter: one recorded
    payload -> its viewable records, camera poses included (from fusion's recorded ServiceInfo, until fusion
    itself answers a "fusion/calibration" query in the recording)."""

    def __init__(self):
        from services.viewer.mcap_sink import ViewableRecords
        self.records = ViewableRecords()
        self.posed = False

    @property
    def failed(self) -> int:
        return self.records.failed

    def __call__(self, topic: str, payload: bytes, log_time: int) -> list[tuple]:
        from services.viewer.mcap_sink import encoded
        out = []
        if not self.posed and topic.startswith(f"{INFO}/fusion"):
            poses = poses_from_fusion_info(payload)
            if poses is not None:
                self.posed = True
                out = [(t, *encoded(t, m), log_time) for t, m in self.records.bridge.poses(poses, log_time)]
        return out + self.records(topic, payload, log_time)


def export_foxglove(src: str, dst: str) -> dict:
    """Write the viewable channels of recording `src` into a new MCAP `dst`; counts by topic. Nothing
    viewable: no file is written (and one already at `dst` is left as it was)."""
    derive = Viewable()
    reader = RecordingReader(src)
    part = dst + PART_SUFFIX  # renamed when complete: a failed export leaves no file that looks finished
    writer = None
    counts: dict[str, int] = {}
    try:
        writer = RecordingWriter(part)
        for rec in reader.messages():
            if rec.encoding != MESSAGE_ENCODING:
                continue  # already a viewable copy (record --viewable): made again from the exact one
            for record in derive(rec.topic, rec.payload, rec.log_time):
                writer.write_foreign(*record)
                counts[record[0]] = counts.get(record[0], 0) + 1
        writer.close()
        if counts:
            os.replace(part, dst)
    finally:
        if writer is not None:   # as recover does (recording_tools.py): close() would write again, and on a
            writer.discard()     # full disk raise again before the .part was removed
        if os.path.exists(part):
            os.remove(part)
    return {"topics": counts, "corrupt": list(reader.corrupt), "failed": derive.failed,
            "ends_early": None if reader.finished else (reader.error or "no footer")}
