"""The default layout: images left, the robot in 3D in the middle, curves and events right."""

from __future__ import annotations

import rerun.blueprint as rrb


def default_blueprint(prefixes: list[str] | None = None) -> rrb.Blueprint:
    prefixes = prefixes or [""]
    columns = []
    for pre in prefixes:
        title = pre.strip("/") or "session"
        images = rrb.Vertical(
            rrb.Spatial2DView(name=f"colour + labels ({title})", origin=f"{pre}camera/color"),
            rrb.Spatial2DView(name=f"depth ({title})", origin=f"{pre}camera/depth"),
        )
        # eye ~0.3 m from the robot, looking at its middle: the ~0.1 m robot fills the view
        eye = rrb.EyeControls3D(position=[0.13, -0.13, 0.11], look_target=[0.0, 0.0, 0.05], eye_up=[0.0, 0.0, 1.0])
        scene = rrb.Spatial3DView(name=f"robot_base ({title})", origin=f"{pre}world", eye_controls=eye)
        plots = rrb.Vertical(
            rrb.TimeSeriesView(name="tendon displacement (mm)", origin=f"{pre}plots/tendons"),
            rrb.TimeSeriesView(name="label error vs truth (mm)", origin=f"{pre}plots/label_error"),
            rrb.TimeSeriesView(name="estimate error vs truth (mm)", origin=f"{pre}plots/estimate_error"),
            rrb.TimeSeriesView(name="tendon sync: encoder bracket (ms), error vs truth (µm)", origin=f"{pre}plots/sync"),
            rrb.TimeSeriesView(name="camera clock: arrival residual (µs)", origin=f"{pre}plots/clock"),
            rrb.TimeSeriesView(name="flagged markers per frame", origin=f"{pre}plots/qc"),
            rrb.Tabs(rrb.TextLogView(name="events", origin=f"{pre}events"),
                     rrb.TextDocumentView(name="session", origin=f"{pre}session")),
            row_shares=[3, 2, 2, 1, 1, 1, 2],
        )
        columns.append(rrb.Horizontal(images, scene, plots, column_shares=[2, 3, 2]))
    body = columns[0] if len(columns) == 1 else rrb.Tabs(*columns)
    return rrb.Blueprint(body, rrb.TimePanel(state="collapsed", timeline="host_time"), rrb.SelectionPanel(state="collapsed"),
                         rrb.BlueprintPanel(state="collapsed"))
