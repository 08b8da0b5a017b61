"""docs/foxglove-layout.json, built with the foxglove-sdk's layout types.

    python -m emulator.foxglove_layout > docs/foxglove-layout.json

3D panel on /scene (fixed frame ``world``), a plot of /order (psi and neighbour counts),
a table of the scene's entities (each UAV's state and fault in its metadata) and the log
panel on /events. tests/test_foxglove.py checks the file equals this output.
"""

from __future__ import annotations

import json

import foxglove.layouts as fl

from emulator.foxglove_scene import EVENTS_TOPIC, ORDER_TOPIC, SCENE_TOPIC, TF_TOPIC, WORLD_FRAME


def layout() -> fl.Layout:
    three_d = fl.ThreeDeePanel(title="swarm", config=fl.ThreeDeeConfig(
        fixed_frame=WORLD_FRAME, follow_tf=WORLD_FRAME,
        topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                TF_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    plot = fl.PlotPanel(title="order psi and neighbours", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"{ORDER_TOPIC}.psi", label="psi"),
        fl.PlotSeries(value=f"{ORDER_TOPIC}.neighbours_mean", label="neighbours (mean)"),
        fl.PlotSeries(value=f"{ORDER_TOPIC}.neighbours_min", label="neighbours (min)"),
    ], show_legend=True))
    table = fl.TablePanel(title="UAV state", config=fl.TableConfig(
        topic_path=f'{SCENE_TOPIC}.entities[:]{{frame_id=="{WORLD_FRAME}"}}'))
    logs = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=EVENTS_TOPIC))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=plot), fl.SplitItem(proportion=1, content=table),
        fl.SplitItem(proportion=1, content=logs)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=three_d), fl.SplitItem(proportion=1, content=right)]))


def layout_text() -> str:
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_text(), end="")
