"""`sculptbot view`: the live cell in Foxglove (services/viewer/service.py), over the bus of a running cell.

    sculptbot view --robot sim                 # then Foxglove: Open connection -> ws://127.0.0.1:8765
"""
from __future__ import annotations

import argparse

from sculptbot.apps.arg_types import int_in
from sculptbot.runtime.session import add_bus_args, config_from_args, key_name
from sculptbot.runtime.ports import NAME


def camera_names(text: str) -> list[str]:
    """argparse type of --cameras: comma-separated camera names, each one key chunk (it becomes part of the
    topic camera/<name>/frames), at least one."""
    names = [c.strip() for c in text.split(",") if c.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"{text!r} names no camera: give e.g. cam0,cam1 (or --no-images)")
    for name in names:
        if not NAME.fullmatch(name):
            raise argparse.ArgumentTypeError(f"{name!r} is no camera name: letters, digits, _ . - only (it becomes "
                                             "part of the topic camera/<name>/frames)")
    return names


def register(sub) -> None:
    p = sub.add_parser("view", help="serve the live cell to Foxglove (WebSocket, Foxglove's schemas)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (0.0.0.0: every interface)")
    p.add_argument("--port", type=int_in(0, 65535), default=8765, help="WebSocket port (Foxglove's default 8765; 0: any)")
    p.add_argument("--cameras", type=camera_names, default="cam0,cam1,cam2,cam3",
                   help="cameras whose images to show, comma-separated (raw or compressed frames)")
    p.add_argument("--no-images", action="store_true", help="no camera images (saves about 1.5 MB a frame)")
    p.add_argument("--no-predict", action="store_true",
                   help="do not ask the model for the chosen grasp's predicted next cloud")
    p.add_argument("--name", type=key_name, default="viewer", help="the service's name on the bus")
    add_bus_args(p)
    p.set_defaults(func=cmd_view)


def cmd_view(args) -> int:
    from sculptbot.runtime.live import run_live
    from services.viewer.bridge import SdkMissing, require_sdk
    from services.viewer.service import ViewerService
    try:
        require_sdk()
    except SdkMissing as exc:
        raise SystemExit(str(exc)) from None
    config = ViewerService.Config(host=args.host, port=args.port, cameras=list(args.cameras),
                                  images=not args.no_images, predict=not args.no_predict)
    return run_live(ViewerService(config, name=args.name), config_from_args(args))
