"""`sculptbot view`: the live cell in Foxglove (services/viewer/service.py), over the bus of a running cell.

    sculptbot view --robot sim                 # then Foxglove: Open connection -> ws://127.0.0.1:8765
"""
from __future__ import annotations

from sculptbot.apps.arg_types import int_in
from sculptbot.runtime.bus import add_bus_args, config_from_args


def register(sub) -> None:
    p = sub.add_parser("view", help="serve the live cell to Foxglove (WebSocket, Foxglove's schemas)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (0.0.0.0: every interface)")
    p.add_argument("--port", type=int_in(0, 65535), default=8765, help="WebSocket port (Foxglove's default 8765; 0: any)")
    p.add_argument("--cameras", default="cam0,cam1,cam2,cam3", help="cameras whose images to show")
    p.add_argument("--no-images", action="store_true", help="no camera images (saves about 1.5 MB a frame)")
    p.add_argument("--no-predict", action="store_true",
                   help="do not ask the model for the chosen grasp's predicted next cloud")
    p.add_argument("--name", default="viewer", help="the service's name on the bus")
    add_bus_args(p)
    p.set_defaults(func=cmd_view)


def cmd_view(args) -> int:
    from sculptbot.runtime.service import run_live
    from services.viewer.service import ViewerService
    config = ViewerService.Config(host=args.host, port=args.port, cameras=[c for c in args.cameras.split(",") if c],
                                  images=not args.no_images, predict=not args.no_predict)
    return run_live(ViewerService(config, name=args.name), config_from_args(args))
