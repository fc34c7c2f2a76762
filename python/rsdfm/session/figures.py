"""Figures of a session in the spirit of the paper's visualisations.

One row per UAV: its camera image; per mode (no collaboration, RS-DFM) its BEV detections over the ground
truth; and, where the model has the heads, the GT instances and, per mode, the predicted instance
segmentation (one colour per instance, as the paper's figure of collaborative segmentation) with the
predicted future centre tracks over the GT tracks (as its figure of trajectory prediction).

One :class:`SessionFigure` serves every frame of a session. Its layout is fixed when it is built, and the
static part (axes, ticks and tick labels: most of what text rendering costs) is drawn once into a
background. A frame only replaces the data of the artists that change, restores the background, draws
those artists over it (matplotlib's blitting) and writes the pixels at a fast zlib level.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import Collection, LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.image import AxesImage
from PIL import Image

from rsdfm.geometry import BevGrid, box_corners_xy
from rsdfm.session.agent import AgentPerception
from rsdfm.session.foxglove import instance_colours, instance_image
from rsdfm.session.runner import FrameResult

GT_EDGE = "#2ca02c"
PREDICTION_EDGE = "#d62728"
UAV_COLOUR = "#1f77b4"
GT_TRACK_COLOUR = "#404040"
GT_SOURCE = "gt"
SOLO_MODE = "no_collab"
SOURCE_NAMES = {GT_SOURCE: "GT", SOLO_MODE: "no collaboration", "rsdfm": "RS-DFM"}

# Fixed layout, in inches: a square panel per cell with room for its tick labels and title.
PANEL = 2.7
PAD_LEFT, PAD_RIGHT, PAD_BOTTOM, PAD_TOP = 0.45, 0.1, 0.3, 0.25
CELL_WIDTH, CELL_HEIGHT = PAD_LEFT + PANEL + PAD_RIGHT, PAD_BOTTOM + PANEL + PAD_TOP
HEADER = 0.4
DPI = 100
# zlib level 1 writes a demo frame about twice as fast as PNG's default 6, for files ~20 % larger.
PNG_COMPRESS_LEVEL = 1

AnyCollection = TypeVar("AnyCollection", bound=Collection)


@dataclass(frozen=True)
class Instances:
    """An instance segmentation and the future centre tracks of its instances, in an ego's ground frame.

    Attributes:
        map: ``[Y, X]`` int on the BEV grid (docs/design.md §4), 0 background and k > 0 instance k; None when
            there is no segmentation (the model has no such head).
        tracks: instance id → ``[T_future + 1, 2]`` (x, y) metres of its centre, present first; None when
            there is no prediction (the model has no such head).
    """

    map: np.ndarray | None = None
    tracks: Mapping[int, np.ndarray] | None = None

    def __post_init__(self) -> None:
        if self.map is not None and (self.map.ndim != 2 or not np.issubdtype(self.map.dtype, np.integer)):
            raise ValueError(f"an instance map is [Y, X] of integers, got {self.map.dtype} {self.map.shape}")
        for instance, track in (self.tracks or {}).items():
            if track.ndim != 2 or track.shape[1] != 2 or len(track) < 1:
                raise ValueError(f"the track of instance {instance} is [T + 1, 2], got {track.shape}")

    def parts(self) -> str:
        """What it holds, for a panel title: "instances + tracks", "instances", "tracks" or "none"."""
        held = [name for name, part in (("instances", self.map), ("tracks", self.tracks)) if part is not None]
        return " + ".join(held) or "none"


@dataclass(frozen=True)
class UavView:
    """What a figure shows of one UAV in one frame.

    Attributes:
        camera: ``[H, W, 3]`` uint8 image.
        perceptions: mode → the ego's detections, drawn as boxes over its heat map.
        gt_boxes: ``[M, 9]`` ground-truth boxes in the ego's ground frame.
        instances: mode → the ego's predicted instances and tracks; empty without those heads.
        gt_instances: the GT instances and future tracks; None to leave them out.
    """

    camera: np.ndarray
    perceptions: Mapping[str, AgentPerception]
    gt_boxes: np.ndarray
    instances: Mapping[str, Instances] = field(default_factory=dict)
    gt_instances: Instances | None = None

    def instance_sources(self) -> dict[str, Instances]:
        """The instance panels of this UAV in order: the GT first, then each mode."""
        gt = {} if self.gt_instances is None else {GT_SOURCE: self.gt_instances}
        return {**gt, **self.instances}


def _ground_corners(boxes: np.ndarray) -> np.ndarray:
    """``[K, 9]`` boxes (x, y, z, w, l, h, yaw, …) → ``[K, 4, 2]`` ground-plane corners."""
    return box_corners_xy(boxes[:, :2], boxes[:, 4], boxes[:, 3], boxes[:, 6])


class _Panel:
    """One axes and its dynamic artists: the ones a frame changes and the ones drawn over those. They are
    kept out of the background and drawn over it, in z-order, for every frame."""

    def __init__(self, axes: Axes) -> None:
        self.axes = axes
        axes.set_title("", fontsize=8)
        self.dynamic: list[Artist] = []
        self._make_dynamic(axes.title)

    def _make_dynamic(self, *artists: Artist) -> None:
        for artist in artists:
            artist.set_animated(True)
        self.dynamic = sorted([*self.dynamic, *artists], key=Artist.get_zorder)

    def draw(self) -> None:
        for artist in self.dynamic:
            self.axes.draw_artist(artist)


class _CameraPanel(_Panel):
    def __init__(self, axes: Axes, shape: tuple[int, ...]) -> None:
        super().__init__(axes)
        axes.set_axis_off()
        self.image = axes.imshow(np.zeros(shape, dtype=np.uint8))
        self._make_dynamic(self.image)

    def show(self, title: str, camera: np.ndarray) -> None:
        self.axes.title.set_text(title)
        self.image.set_data(camera)


class _BevPanel(_Panel):
    """A panel of the BEV grid: fixed limits and ticks, and the UAV at the origin heading +x."""

    def __init__(self, axes: Axes, grid: BevGrid) -> None:
        super().__init__(axes)
        self.grid = grid
        axes.set_xlim(grid.x_min, grid.x_max)
        axes.set_ylim(grid.y_min, grid.y_max)
        axes.set_aspect("equal")
        axes.tick_params(labelsize=6)
        (uav,) = axes.plot([0.0], [0.0], marker=(3, 0, -90), color=UAV_COLOUR, markersize=8, zorder=4)
        self._make_dynamic(uav, *axes.spines.values())  # both lie over the images, so they are redrawn

    def _image(self, data: np.ndarray, **style: Any) -> AxesImage:
        """A dynamic image of ``[Y, X, …]`` grid data; display only: origin "lower" puts row 0 (y_min)
        at the bottom, as y grows upwards in the ground frame."""
        grid = self.grid
        extent = (grid.x_min, grid.x_max, grid.y_min, grid.y_max)
        image = self.axes.imshow(data, origin="lower", extent=extent, **style)
        self._make_dynamic(image)
        return image

    def _collection(self, collection: AnyCollection) -> AnyCollection:
        self.axes.add_collection(collection, autolim=False)
        self._make_dynamic(collection)
        return collection


class _DetectionPanel(_BevPanel):
    """Heat map, GT boxes (green) and detections (red) of one ego in one mode."""

    def __init__(self, axes: Axes, grid: BevGrid) -> None:
        super().__init__(axes, grid)
        self.heatmap = self._image(np.zeros(grid.shape), cmap="Greys", vmin=0.0, vmax=1.0, alpha=0.6)
        self.gt, self.detections = (
            self._collection(PolyCollection([], facecolors="none", edgecolors=edge, linewidths=0.9))
            for edge in (GT_EDGE, PREDICTION_EDGE)
        )

    def show(self, title: str, perception: AgentPerception, gt_boxes: np.ndarray, min_score: float) -> None:
        self.axes.title.set_text(title)
        self.heatmap.set_data(perception.heatmap)
        self.gt.set_verts(list(_ground_corners(gt_boxes)))
        self.detections.set_verts(list(_ground_corners(perception.boxes[perception.scores >= min_score])))


class _InstancePanel(_BevPanel):
    """Instances (a colour each) with their future centre tracks, over reference (GT) tracks, dashed."""

    def __init__(self, axes: Axes, grid: BevGrid) -> None:
        super().__init__(axes, grid)
        self.blank = np.zeros((*grid.shape, 4), dtype=np.uint8)
        self.instances = self._image(self.blank, interpolation="nearest")
        self.reference = self._collection(
            LineCollection([], colors=GT_TRACK_COLOUR, linewidths=0.8, linestyles="--")
        )
        self.tracks = self._collection(LineCollection([], linewidths=1.4, alpha=0.75))
        self.present = axes.scatter(np.empty(0), np.empty(0), s=7, zorder=3)
        self._make_dynamic(self.present)

    def show(self, title: str, shown: Instances, reference_tracks: Mapping[int, np.ndarray] | None) -> None:
        if shown.map is not None and shown.map.shape != self.grid.shape:
            raise ValueError(f"instance map {shown.map.shape} on a grid of {self.grid.shape}")
        self.axes.title.set_text(title)
        self.instances.set_data(self.blank if shown.map is None else instance_image(shown.map))
        self.reference.set_segments(list((reference_tracks or {}).values()))
        tracks = shown.tracks or {}
        colours = instance_colours(np.fromiter(tracks, dtype=np.int64, count=len(tracks)))
        self.tracks.set_segments(list(tracks.values()))
        self.tracks.set_color(colours.tolist())
        self.present.set_offsets(np.array([track[0] for track in tracks.values()]).reshape(-1, 2))
        self.present.set_color(colours.tolist())


def _detection_title(uav: int, mode: str, perception: AgentPerception) -> str:
    title = f"UAV{uav} {SOURCE_NAMES.get(mode, mode)}"
    if mode == SOLO_MODE:
        return title
    return f"{title} (peers {', '.join(str(p) for p in perception.peers) or 'none'})"


@dataclass(frozen=True)
class _RowLayout:
    uav: int
    camera_shape: tuple[int, ...]
    modes: tuple[str, ...]
    instance_sources: tuple[str, ...]

    @property
    def panels(self) -> int:
        return 1 + len(self.modes) + len(self.instance_sources)


def _layout_of(views: Mapping[int, UavView]) -> tuple[_RowLayout, ...]:
    """The panels a frame needs: a row per UAV (by id) of camera | detections per mode | instances."""
    return tuple(
        _RowLayout(uav, view.camera.shape, tuple(view.perceptions), tuple(view.instance_sources()))
        for uav, view in sorted(views.items())
    )


class _Row:
    """The panels of one UAV, left to right at fixed positions."""

    def __init__(self, figure: Figure, grid: BevGrid, layout: _RowLayout, row: int) -> None:
        width, height = figure.get_size_inches()
        bottom = height - HEADER - (row + 1) * CELL_HEIGHT + PAD_BOTTOM
        axes = iter(
            figure.add_axes(
                ((col * CELL_WIDTH + PAD_LEFT) / width, bottom / height, PANEL / width, PANEL / height)
            )
            for col in range(layout.panels)
        )
        self.camera = _CameraPanel(next(axes), layout.camera_shape)
        self.detections = {mode: _DetectionPanel(next(axes), grid) for mode in layout.modes}
        self.instances = {source: _InstancePanel(next(axes), grid) for source in layout.instance_sources}

    def panels(self) -> list[_Panel]:
        return [self.camera, *self.detections.values(), *self.instances.values()]

    def show(self, uav: int, view: UavView, min_score: float) -> None:
        self.camera.show(f"UAV{uav} camera", view.camera)
        for mode, panel in self.detections.items():
            perception = view.perceptions[mode]
            panel.show(_detection_title(uav, mode, perception), perception, view.gt_boxes, min_score)
        gt_tracks = None if view.gt_instances is None else view.gt_instances.tracks
        for source, instances in view.instance_sources().items():
            title = f"UAV{uav} {SOURCE_NAMES.get(source, source)}: {instances.parts()}"
            self.instances[source].show(title, instances, None if source == GT_SOURCE else gt_tracks)


class SessionFigure:
    """One figure reused for every frame of a session; :meth:`write` renders a frame to a PNG.

    The layout follows the views of a frame (UAVs, modes, which heads exist, camera size) and is rebuilt
    only when a frame brings a different one, so consecutive frames only redraw what changes.
    """

    def __init__(self, grid: BevGrid, min_score: float) -> None:
        self.grid = grid
        self.min_score = min_score
        self.figure = Figure(dpi=DPI)
        self._canvas = FigureCanvasAgg(self.figure)
        self._layout: tuple[_RowLayout, ...] = ()
        self._rows: dict[int, _Row] = {}

    def _build(self, layout: tuple[_RowLayout, ...]) -> None:
        """Place every panel and draw the static background once."""
        self.figure.clear()
        columns = max(row.panels for row in layout)
        self.figure.set_size_inches(columns * CELL_WIDTH, HEADER + len(layout) * CELL_HEIGHT)
        self._rows = {row.uav: _Row(self.figure, self.grid, row, index) for index, row in enumerate(layout)}
        self._legend = f"boxes: green ground truth, red detections (score ≥ {self.min_score})"
        if any(row.instance_sources for row in layout):
            self._legend += "; instances: a colour each, with their future tracks; dashed: GT tracks"
        top = 1 - 0.25 * HEADER / self.figure.get_figheight()
        self._title = self.figure.suptitle("", fontsize=9, y=top, va="top")
        self._title.set_animated(True)
        self._canvas.draw()
        self._background = self._canvas.copy_from_bbox(self.figure.bbox)
        self._layout = layout

    def write(self, title: str, views: Mapping[int, UavView], out_path: Path) -> Path:
        """Render one frame (UAV id → its view) under ``title`` to the PNG ``out_path``."""
        layout = _layout_of(views)
        if layout != self._layout:
            self._build(layout)
        for uav, view in views.items():
            self._rows[uav].show(uav, view, self.min_score)
        self._title.set_text(f"{title} — {self._legend}")
        self._canvas.restore_region(self._background)
        for row in self._rows.values():
            for panel in row.panels():
                panel.draw()
        self.figure.draw_artist(self._title)
        out_path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.asarray(self._canvas.buffer_rgba())).save(
            out_path, compress_level=PNG_COMPRESS_LEVEL
        )
        return out_path


def uav_views(frame: FrameResult, cameras: Mapping[int, np.ndarray]) -> dict[int, UavView]:
    """The views of a session frame: per UAV its camera ``[H, W, 3]``, each mode's detections and the GT,
    and with the model's tasks each mode's instances and tracks over the GT's."""
    truths = frame.instance_truth or {}
    views = {}
    for uav, modes in frame.perceptions.items():
        predicted = {
            mode: _instances(p.instances, p.track_ids, p.tracks)
            for mode, p in modes.items()
            if p.instances is not None
        }
        truth = truths.get(uav)
        gt = None if truth is None else _instances(truth.instances, truth.track_ids, truth.tracks)
        views[uav] = UavView(cameras[uav], modes, frame.ground_truth[uav][0], predicted, gt)
    return views


def _instances(
    instance_map: np.ndarray | None, track_ids: np.ndarray | None, tracks: np.ndarray | None
) -> Instances:
    """An :class:`Instances` of a map and its tracks ``[I, T, 2]`` of ids ``[I]`` (None: no prediction)."""
    by_id = (
        None if track_ids is None or tracks is None else dict(zip(track_ids.tolist(), tracks, strict=True))
    )
    return Instances(instance_map, by_id)
