"""The Foxglove layout of the viewer's topics (bridge.py), written to services/viewer/layout.json:
`python -m services.viewer.layout`; tests/test_viewer.py checks the file is current. Foxglove: Layouts ->
Import from file. Left, the 3D scene (the clay as observed, the target, the model's predicted next cloud,
the chosen grasp's fingertip boxes, the cameras' and the fingertips' frames); right, the four cameras and
the CD per step (observed and predicted), with the planner in use in a raw-message panel.
"""
from __future__ import annotations

import json
import os

LAYOUT_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "layout.json")
CLOUD_COLORS = {"/view/fusion/clay_cloud": "#d9a066", "/view/planner/target": "#4da3ff", "/view/model/predicted_cloud": "#8ee07a"}


def build() -> dict:
    import foxglove.layouts as fl
    topics = {t: fl.BaseRendererPointCloudTopicSettings(visible=True, color_mode="flat", flat_color=c, point_size=3)
              for t, c in CLOUD_COLORS.items()}
    topics["/view/planner/grasp"] = fl.BaseRendererSceneUpdateTopicSettings(visible=True)
    scene = fl.ThreeDeePanel(title="clay, target, prediction, grasp",
                             config=fl.ThreeDeeConfig(follow_tf="robot", topics=topics))
    cameras = [fl.SplitItem(content=fl.ImagePanel(title=cam, config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(image_topic=f"/view/camera/{cam}/color")))) for cam in ("cam0", "cam1", "cam2", "cam3")]
    plot = fl.PlotPanel(title="CD per step", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value="/view/sculpt/cd.observed_cd", label="observed (fused cloud to target)"),
        fl.PlotSeries(value="/view/planner/step.predicted_cd", label="predicted for the chosen grasp"),
        fl.PlotSeries(value="/view/planner/step.current_cd", label="planner's current CD")], show_legend=True))
    planner = fl.RawMessagesPanel(title="planner in use", config=fl.RawMessagesConfig(topic_path="/view/planner/state"))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="row", items=cameras[:2])),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="row", items=cameras[2:])),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(proportion=2, content=plot), fl.SplitItem(proportion=1, content=planner)]))])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1, content=scene), fl.SplitItem(proportion=1, content=right)]))
    return json.loads(layout.to_json())


def render() -> str:
    return json.dumps(build(), indent=1, sort_keys=True) + "\n"


if __name__ == "__main__":
    with open(LAYOUT_PATH, "w") as f:
        f.write(render())
    print(f"wrote {LAYOUT_PATH}")
