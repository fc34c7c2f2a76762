"""Session figures on synthetic frames: panels and titles, PNG output, instance colours, reuse, bad input."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image

from conftest import TINY_DATA, save_untrained_checkpoint
from rsdfm import cli
from rsdfm.geometry import BevGrid
from rsdfm.session.agent import AgentPerception
from rsdfm.session.figures import Instances, SessionFigure, UavView, instance_colours, instance_image

# X ≠ Y and an off-centre origin, so that a swapped axis or a flipped row order cannot pass unnoticed.
GRID = BevGrid(-12.0, 12.0, -6.0, 12.0, 0.75)  # 24 rows × 32 columns
MIN_SCORE = 0.3
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def cell_centre(row: int, col: int) -> tuple[float, float]:
    """(x, y) metres of a cell centre, written out from docs/design.md §4."""
    return -12.0 + (col + 0.5) * 0.75, -6.0 + (row + 0.5) * 0.75


def perception(seed: int, peers: tuple[int, ...]) -> AgentPerception:
    rng = np.random.default_rng(seed)
    boxes = np.zeros((3, 9))
    boxes[:, :2] = rng.uniform(-5, 5, (3, 2))
    boxes[:, 3:6] = (1.8, 4.5, 1.5)
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, 3)
    return AgentPerception(
        boxes=boxes,
        scores=np.array([0.9, 0.5, 0.1]),
        labels=np.zeros(3, dtype=np.int64),
        heatmap=rng.uniform(0, 1, GRID.shape),
        peers=peers,
    )


def instances(blocks: dict[int, tuple[int, int]], *, shift: float = 0.0, tracks: bool = True) -> Instances:
    """2 × 2-cell instances with their lower-left cell at (row, col), moving +x by 1 m a step."""
    instance_map = np.zeros(GRID.shape, dtype=np.int64)
    centres = {}
    for instance, (row, col) in blocks.items():
        instance_map[row : row + 2, col : col + 2] = instance
        x, y = cell_centre(row, col)
        centres[instance] = np.array([[x + 0.375 + shift + t, y + 0.375] for t in range(4)])
    return Instances(instance_map, centres if tracks else None)


def views(seed: int, blocks: dict[int, tuple[int, int]] | None = None) -> dict[int, UavView]:
    """Two UAVs; with ``blocks``, each also has GT and per-mode instances (the same blocks)."""
    rng = np.random.default_rng(seed)
    out = {}
    for uav, peer in ((1, 2), (2, 1)):
        extra = {}
        if blocks is not None:
            extra = {
                "instances": {"no_collab": instances(blocks, shift=0.5), "rsdfm": instances(blocks)},
                "gt_instances": instances(blocks),
            }
        out[uav] = UavView(
            camera=rng.integers(0, 256, (18, 32, 3), dtype=np.uint8),
            perceptions={
                "no_collab": perception(seed + uav, ()),
                "rsdfm": perception(seed + 10 * uav, (peer,)),
            },
            gt_boxes=perception(seed + 100 * uav, ()).boxes,
            **extra,
        )
    return out


def titles(figure: SessionFigure) -> list[str]:
    return [axes.get_title() for axes in figure.figure.axes]


def pixels(path: Path) -> np.ndarray:
    with Image.open(path) as image:
        return np.asarray(image.convert("RGBA"))


def pixel_at(figure: SessionFigure, picture: np.ndarray, title: str, x: float, y: float) -> np.ndarray:
    """The RGBA pixel of the PNG where the ground point (x, y) of the panel titled ``title`` is drawn."""
    (axes,) = [axes for axes in figure.figure.axes if axes.get_title() == title]
    px, py = axes.transData.transform((x, y))
    return picture[picture.shape[0] - 1 - int(py), int(px)]  # display y grows upwards, PNG rows down


def test_detection_only_figure_has_camera_and_both_modes_per_uav(tmp_path: Path) -> None:
    figure = SessionFigure(GRID, MIN_SCORE)
    path = figure.write("frame 0", views(0), tmp_path / "figures" / "frame_000.png")
    assert titles(figure) == [
        "UAV1 camera",
        "UAV1 no collaboration",
        "UAV1 RS-DFM (peers 2)",
        "UAV2 camera",
        "UAV2 no collaboration",
        "UAV2 RS-DFM (peers 1)",
    ]
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    with Image.open(path) as image:
        image.verify()
    width, height = figure.figure.get_size_inches() * figure.figure.dpi
    assert pixels(path).shape == (round(height), round(width), 4)
    np.testing.assert_array_equal(pixels(path), np.asarray(figure.figure.canvas.buffer_rgba()))
    assert "frame 0 — boxes" in figure.figure.texts[0].get_text()


def test_heads_add_gt_and_per_mode_instance_panels(tmp_path: Path) -> None:
    figure = SessionFigure(GRID, MIN_SCORE)
    full = pixels(figure.write("frame 0", views(0, {1: (2, 3)}), tmp_path / "full.png"))
    row = [
        "camera",
        "no collaboration",
        "RS-DFM (peers 2)",
        "GT: instances + tracks",
        "no collaboration: instances + tracks",
        "RS-DFM: instances + tracks",
    ]
    assert titles(figure)[:6] == [f"UAV1 {title}" for title in row]
    assert len(titles(figure)) == 12
    assert "dashed: GT tracks" in figure.figure.texts[0].get_text()

    on_track = (-7.0, -3.75)  # on instance 1's future track, beyond its cells
    red, green, blue, _ = pixel_at(figure, full, "UAV1 GT: instances + tracks", *on_track).astype(int)
    assert max(red, green, blue) - min(red, green, blue) > 60  # the track's colour, not grey or white

    without_tracks = {1: instances({1: (2, 3)}, tracks=False)}
    segmentation_only = {
        uav: replace(view, instances={"rsdfm": without_tracks[1]}) for uav, view in views(0).items()
    }
    picture = pixels(figure.write("frame 1", segmentation_only, tmp_path / "segmentation.png"))
    assert titles(figure)[:4] == [
        "UAV1 camera",
        "UAV1 no collaboration",
        "UAV1 RS-DFM (peers 2)",
        "UAV1 RS-DFM: instances",
    ]
    assert len(titles(figure)) == 8
    np.testing.assert_array_equal(pixel_at(figure, picture, "UAV1 RS-DFM: instances", *on_track), [255] * 4)


def test_instance_colours_depend_on_the_id_alone_and_differ_between_ids() -> None:
    ids = np.arange(1, 201)
    colours = np.round(instance_colours(ids) * 255).astype(np.uint8)
    assert len({tuple(c) for c in colours}) == len(ids)  # distinct, even after 8-bit quantisation
    np.testing.assert_array_equal(
        instance_colours(np.array([7])), instance_colours(np.array([40, 7, 2]))[1:2]
    )
    image = instance_image(np.array([[0, 7], [2, 7]]))
    assert image[0, 0, 3] == 0  # background is transparent
    np.testing.assert_array_equal(image[0, 1], image[1, 1])
    assert image[0, 1, 3] == image[1, 0, 3] == 255 and not np.array_equal(image[0, 1], image[1, 0])


def test_instances_keep_their_colour_across_frames_where_the_grid_puts_them(tmp_path: Path) -> None:
    """Instance 3 moves and its neighbours change (it is the lowest id, then the second) between frames;
    its pixels keep one colour, drawn where docs/design.md §4 puts its cells (row 0 at y_min), and instance 4
    has another colour."""
    figure = SessionFigure(GRID, MIN_SCORE)
    first = pixels(figure.write("frame 0", views(0, {3: (2, 25), 4: (18, 4)}), tmp_path / "a.png"))
    first_3 = pixel_at(figure, first, "UAV1 GT: instances + tracks", *cell_centre(2, 25))
    first_4 = pixel_at(figure, first, "UAV1 GT: instances + tracks", *cell_centre(18, 4))
    flipped = pixel_at(figure, first, "UAV1 GT: instances + tracks", *cell_centre(GRID.height - 3, 25))
    second = pixels(figure.write("frame 1", views(1, {1: (2, 25), 3: (20, 10)}), tmp_path / "b.png"))
    second_3 = pixel_at(figure, second, "UAV1 GT: instances + tracks", *cell_centre(20, 10))
    np.testing.assert_array_equal(first_3, second_3)
    assert first_3[3] == 255 and not np.array_equal(first_3, first_4)
    np.testing.assert_array_equal(flipped, [255, 255, 255, 255])  # the mirrored row is background


def test_a_reused_figure_draws_a_frame_exactly_as_a_fresh_one(tmp_path: Path) -> None:
    """Pixel-identical: reuse only swaps data over the same background, so no state carries over."""
    reused = SessionFigure(GRID, MIN_SCORE)
    frame_0 = pixels(reused.write("frame 0", views(0, {3: (2, 25), 4: (18, 4)}), tmp_path / "r0.png"))
    frame_1 = pixels(reused.write("frame 1", views(1, {9: (2, 20)}), tmp_path / "r1.png"))
    fresh_1 = pixels(
        SessionFigure(GRID, MIN_SCORE).write("frame 1", views(1, {9: (2, 20)}), tmp_path / "f1.png")
    )
    assert not np.array_equal(frame_0, frame_1)
    np.testing.assert_array_equal(frame_1, fresh_1)
    # A frame with another layout (no heads) rebuilds the figure, again as a fresh one draws it.
    frame_2 = pixels(reused.write("frame 2", views(2), tmp_path / "r2.png"))
    fresh_2 = pixels(SessionFigure(GRID, MIN_SCORE).write("frame 2", views(2), tmp_path / "f2.png"))
    np.testing.assert_array_equal(frame_2, fresh_2)


def test_bad_instances_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="integers"):
        Instances(np.zeros(GRID.shape, dtype=np.float32))
    with pytest.raises(ValueError, match="instance 2"):
        Instances(tracks={2: np.zeros((4, 3))})
    transposed = Instances(np.zeros(GRID.shape[::-1], dtype=np.int64))
    wrong_grid = {uav: replace(view, gt_instances=transposed) for uav, view in views(0).items()}
    with pytest.raises(ValueError, match="grid"):
        SessionFigure(GRID, MIN_SCORE).write("frame 0", wrong_grid, tmp_path / "x.png")


def test_demo_without_figures_writes_no_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    checkpoint = save_untrained_checkpoint(tmp_path / "tiny.pt")
    session = tmp_path / "session.yaml"
    session.write_text(
        yaml.safe_dump(
            {
                "session": {
                    "data": str(TINY_DATA),
                    "frames": 1,
                    "checkpoint": str(checkpoint),
                }
            }
        )
    )
    out = tmp_path / "demo"
    assert cli.main(["demo", "--config", str(session), "--out", str(out), "--no-figures"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["detections.json", "metrics.json", "session.mcap"]
    printed = [line.split()[0] for line in capsys.readouterr().out.splitlines()[-3:]]
    assert printed == ["recording", "detections", "metrics"]  # and no "figures" line
