"""The Foxglove layout of a swarm (examples/foxglove/skein.json), built with foxglove-sdk's
layout types so that it stays in the format the app imports.

A 3D panel in frame `map` with every scene topic (the live view's and the recordings'),
a Map panel of the vehicles' LocationFix topics, the `/skein/fleet` table, and plots of
the setpoint gaps and batteries. Regenerate the file with
`python -m replay.foxglove_layout > examples/foxglove/skein.json` (a test checks it).
"""

from __future__ import annotations

import json

import foxglove.layouts as fl

from replay import live_scene as ls
from replay.foxglove import FRAME_ID

SCENE_TOPICS = (ls.TOPIC_SCENE, ls.TOPIC_VEHICLES, ls.TOPIC_TRAILS, ls.TOPIC_HORIZON)


def layout() -> fl.Layout:
    three_d = fl.ThreeDeePanel(title="swarm", config=fl.ThreeDeeConfig(
        follow_tf=FRAME_ID, fixed_frame=FRAME_ID, follow_mode="follow-none",
        topics={t: fl.BaseRendererSceneUpdateTopicSettings(visible=True) for t in SCENE_TOPICS},
        layers={"grid": fl.BaseRendererGridLayerSettings(visible=True, frame_id=FRAME_ID,
                                                         size=200, divisions=20)}))
    fleet = fl.TablePanel(title="fleet", config=fl.TableConfig(
        topic_path=f"{ls.TOPIC_FLEET}.uavs"))
    gaps = fl.PlotPanel(title="largest setpoint gap [ms]", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"{ls.TOPIC_FLEET}.uavs[:].gap_ms", timestamp_method="receiveTime")]))
    battery = fl.PlotPanel(title="battery [fraction]", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"{ls.TOPIC_FLEET}.uavs[:].battery", timestamp_method="receiveTime")]))
    world = fl.MapPanel(title="map (scenarios with an origin)", config=fl.MapConfig(layer="map"))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=fleet),
        fl.SplitItem(proportion=1, content=gaps),
        fl.SplitItem(proportion=1, content=battery),
    ])
    left = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=three_d),
        fl.SplitItem(proportion=1, content=world),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=left), fl.SplitItem(proportion=2, content=right)]))


def layout_text() -> str:
    """The layout as the file holds it: indented JSON and a newline."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_text(), end="")
