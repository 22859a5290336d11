"""The viewer: the cell in Foxglove and Rerun. bridge.py turns SculptBot messages into Foxglove's schemas,
service.py streams them live over Foxglove's WebSocket (`sculptbot view`, kind "viewer"), mcap_sink.py
writes them into MCAP (`record --viewable`, `recordings export --foxglove`)."""
