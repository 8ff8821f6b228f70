"""The maze arena: a floor, wall boxes built from a :class:`Layout`, start and goal markers, cameras."""

from __future__ import annotations

import numpy as np
from dm_control import composer

from guidedog.envs.layout import Layout, wall_boxes

# Geom groups: LiDAR rays see OBSTACLE_GROUP only (walls, pedestrians), never the floor or the robot's own
# geoms (robot.ROBOT_GEOM_GROUP).
FLOOR_GROUP = 0
OBSTACLE_GROUP = 1
HIDDEN_GROUP = 3  # a pool's box that this simulation's maze leaves unused: no contacts, no rays
WALL_HEIGHT = 0.5
WALL_RGBA = (0.45, 0.45, 0.55, 1)


def box_geometry(layout: Layout, boxes) -> np.ndarray:
    """Boxes ``(..., 4)`` of :func:`wall_boxes`, ``(row0, col0, rows, cols)``, as their centre x, y and half-sizes
    x, y in metres ``(..., 4)``."""
    boxes = np.asarray(boxes, dtype=float)
    r, c, nr, nc = (boxes[..., k] for k in range(4))
    centre = layout.cell_to_world(np.stack([r + (nr - 1) / 2, c + (nc - 1) / 2], axis=-1))
    return np.concatenate([centre, np.stack([nc, nr], axis=-1) * layout.cell_size / 2], axis=-1)


class MazeArena(composer.Arena):
    """A composer arena whose walls are the layout's wall cells, all inside one body named ``walls``."""

    def _build(self, layout: Layout, timestep: float = 0.005, name: str = "maze", wall_pool: int = 0):
        """``wall_pool``: that many wall boxes (``wall_k``) instead of the layout's own merged boxes, so a batch can
        give every simulation its own maze by placing, resizing and switching boxes per simulation
        (``Batch.expand``; :func:`guidedog.envs.world.switch_pool`), with no recompilation. The boxes compile at
        fixed spots spread over the grid in reading order (the order :func:`wall_boxes` places a maze's boxes),
        whatever the layout, so every pool of one size has the same bounding-volume tree; every box compiles
        with contacts on, because MuJoCo builds a body's bounding-volume hierarchy from the geoms that collide
        at compile time only. Whoever places a maze's boxes also updates their bounding volumes and switches
        the unused ones off (``World.compile`` does for the layout)."""
        super()._build(name=name)
        self._layout = layout
        model = self.mjcf_model
        model.option.timestep = timestep
        model.visual.headlight.ambient = (0.4, 0.4, 0.4)
        model.visual.quality.shadowsize = 0  # cheap headless rendering
        grid = model.asset.add(
            "texture", name="grid", type="2d", builtin="checker", rgb1=(0.85, 0.85, 0.8),
            rgb2=(0.75, 0.75, 0.7), width=64, height=64,
        )
        floor_mat = model.asset.add("material", name="floor", texture=grid, texrepeat=layout.shape[::-1])
        width, height = layout.size
        self._floor = model.worldbody.add(
            "geom", name="floor", type="plane", size=(width / 2, height / 2, 0.1), material=floor_mat,
            group=FLOOR_GROUP, friction=(1.0, 0.005, 0.0001),
        )
        self._walls_body = model.worldbody.add("body", name="walls")
        cs = layout.cell_size
        if wall_pool:
            spots = np.linspace(0, layout.shape[0] * layout.shape[1] - 1, int(wall_pool)).round().astype(int)
            for k, spot in enumerate(spots):
                x, y = layout.cell_to_world(divmod(int(spot), layout.shape[1]))
                self._walls_body.add(
                    "geom", name=f"wall_{k}", type="box", size=(cs / 2, cs / 2, WALL_HEIGHT / 2),
                    pos=(x, y, WALL_HEIGHT / 2), rgba=WALL_RGBA, group=OBSTACLE_GROUP, contype=1, conaffinity=1,
                )
        for i, (r, c, nr, nc) in enumerate(() if wall_pool else wall_boxes(layout.walls)):
            x, y, sx, sy = (float(v) for v in box_geometry(layout, (r, c, nr, nc)))
            self._walls_body.add(
                "geom", name=f"wall_{i}", type="box", size=(sx, sy, WALL_HEIGHT / 2),
                pos=(x, y, WALL_HEIGHT / 2), rgba=WALL_RGBA, group=OBSTACLE_GROUP,
            )
        # Pedestrians are attached under one body so one contact sensor can match them all.
        self._crowd_body = model.worldbody.add("body", name="crowd")
        self._crowd_site = self._crowd_body.add("site", name="crowd_frame", size=(1e-3,), group=5)
        gx, gy = layout.goal_xy
        sx, sy = layout.start_xy
        model.worldbody.add("site", name="goal", type="cylinder", size=(0.25, 0.002), pos=(gx, gy, 0.002),
                            rgba=(0.1, 0.8, 0.2, 0.6), group=4)
        model.worldbody.add("site", name="start", type="cylinder", size=(0.25, 0.002), pos=(sx, sy, 0.002),
                            rgba=(0.2, 0.4, 0.9, 0.5), group=4)
        model.worldbody.add("light", name="sun", pos=(0, 0, 8), dir=(0, 0, -1), directional=True,
                            castshadow=False, diffuse=(0.6, 0.6, 0.6))
        fovy = 45.0
        cam_height = 0.5 * max(width, height) / np.tan(np.radians(fovy / 2)) * 1.02
        self._top_camera = model.worldbody.add("camera", name="top_down", pos=(0, 0, cam_height),
                                               xyaxes=(1, 0, 0, 0, 1, 0), fovy=fovy)

    @property
    def layout(self) -> Layout:
        return self._layout

    @property
    def walls_body(self):
        return self._walls_body

    @property
    def crowd_body(self):
        return self._crowd_body

    @property
    def crowd_site(self):
        return self._crowd_site

    @property
    def top_camera(self):
        return self._top_camera

    @property
    def floor(self):
        return self._floor

