"""Late collaboration: boxes and vectors move into the ego frame as the geometry says, duplicates merge,
the sparse maps lose no decision, every byte is an encoded message, and the alone mode is the model's."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import TINY_DATA
from rsdfm import codec
from rsdfm.baselines.late import (
    FOREGROUND,
    LateCollaboration,
    circle_nms,
    detection_tensors,
    merge_detections,
    pack_detections,
    relative_pose,
    rotate_vectors,
    transform_boxes,
)
from rsdfm.config import load_config
from rsdfm.data import collate, make_dataset
from rsdfm.geometry import BevGrid, se2_matrix
from rsdfm.models import build_model
from rsdfm.models.checkpoint import save_checkpoint
from rsdfm.models.exchange import CrateExchange
from rsdfm.models.message import bev_header, uav_id
from rsdfm.train.evaluation import frame_inputs

SENDER = torch.tensor([10.0, 5.0, 0.3], dtype=torch.float64)
RECEIVER = torch.tensor([-3.0, 2.0, -1.0], dtype=torch.float64)


@pytest.fixture(scope="module")
def tiny_tasks() -> tuple:
    """An untrained three-task `tiny-tasks` model, its config and the fixture's val split."""
    config = load_config("tiny-tasks")
    torch.manual_seed(0)
    return build_model(config).eval(), config, make_dataset(config, TINY_DATA, "val")


def test_a_box_moves_like_the_world_point_and_heading_it_stands_for() -> None:
    box = torch.tensor([[4.0, -7.0, 1.2, 2.0, 4.5, 1.6, 2.9, 3.0, -1.0]], dtype=torch.float64)
    moved = transform_boxes(box, *relative_pose(SENDER, RECEIVER))[0]
    world = se2_matrix(SENDER.tolist()) @ np.array([4.0, -7.0, 1.0])
    expected = np.linalg.inv(se2_matrix(RECEIVER.tolist())) @ world
    assert moved[:2].tolist() == pytest.approx(expected[:2].tolist(), abs=1e-9)
    heading = 2.9 + 0.3 - (-1.0)
    assert math.cos(moved[6] - heading) == pytest.approx(1.0) and -math.pi <= moved[6] < math.pi
    turn = 0.3 + 1.0
    velocity = [3.0 * math.cos(turn) + 1.0 * math.sin(turn), 3.0 * math.sin(turn) - 1.0 * math.cos(turn)]
    assert moved[7:9].tolist() == pytest.approx(velocity, abs=1e-9)
    assert moved[2:6].tolist() == box[0, 2:6].tolist()  # height and size do not change


def test_vectors_of_a_map_turn_with_the_frames() -> None:
    quarter = torch.tensor([[[0.0, -1.0], [1.0, 0.0]]])  # a sender turned 90° left of its receiver
    maps = torch.zeros(1, 4, 2, 2)
    maps[0, 0], maps[0, 3] = 1.0, 2.0  # vector 0 = (1, 0); vector 1 = (0, 2)
    turned = rotate_vectors(maps, quarter)
    assert turned[0, :, 0, 0].tolist() == pytest.approx([0.0, 1.0, -2.0, 0.0])


def test_circle_nms_merges_a_class_s_duplicates_only() -> None:
    boxes = torch.zeros(4, 9)
    boxes[:, 3:5] = torch.tensor([2.0, 4.0])  # footprint radius 2 m
    boxes[:, 0] = torch.tensor([0.0, 1.5, 1.5, 5.0])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6])
    labels = torch.tensor([0, 0, 1, 0])
    # Box 1 is 1.5 m from box 0 of its class: dropped; box 2 is another class; box 3 is 5 m away.
    assert circle_nms(boxes, scores, labels).tolist() == [0, 2, 3]


def test_merged_detections_are_the_ego_s_and_its_peers_in_its_frame_on_its_grid() -> None:
    grid = BevGrid.square(20.0, 1.0)
    own = {"boxes": torch.zeros(1, 9), "scores": torch.tensor([0.5]), "labels": torch.tensor([0])}
    own["boxes"][0, 3:5] = 1.0
    peer_boxes = torch.zeros(3, 9)
    peer_boxes[:, 3:5] = 1.0
    peer_boxes[:, 0] = torch.tensor([0.1, 8.0, 50.0])  # a duplicate of the ego's box, a new one, off-grid
    peer = {"boxes": peer_boxes, "scores": torch.tensor([0.9, 0.4, 0.8]), "labels": torch.tensor([0, 0, 0])}
    identity = relative_pose(torch.zeros(3), torch.zeros(3))
    merged = merge_detections(own, [pack_detections(peer)], [identity], grid)
    assert merged["boxes"][:, 0].tolist() == pytest.approx([0.1, 8.0])
    assert merged["scores"].tolist() == pytest.approx([0.9, 0.4])


def random_sources(
    count: int, shape: tuple[int, int], steps: int, seed: int
) -> list[dict[str, torch.Tensor]]:
    generator = torch.Generator().manual_seed(seed)

    def uniform(*size: int) -> torch.Tensor:
        return torch.rand(1, *size, *shape, generator=generator)

    sources = []
    for _ in range(count):
        logits = torch.randn(1, 3, *shape, generator=generator) * 3
        sources.append(
            {
                "seg_probability": logits.softmax(dim=1),
                "seg_centerness": uniform(1),
                "seg_offset": uniform(2),
                "pred_foreground": uniform(steps),
                "pred_flow": uniform(2 * steps),
            }
        )
    return sources


def test_sending_only_the_foreground_cells_changes_no_decision(tiny_tasks: tuple) -> None:
    model = tiny_tasks[0]
    late = LateCollaboration(model)
    sources = random_sources(3, (12, 12), steps=3, seed=1)
    sparse = [sources[0]]
    for source in sources[1:]:
        sent = (late.foreground(source).amax(dim=1, keepdim=True) > FOREGROUND).float()
        sparse.append({name: maps * sent for name, maps in source.items()})
    assert 0 < float(sent.mean()) < 1
    dense_maps, sparse_maps = late.merge_maps({}, sources), late.merge_maps({}, sparse)
    for name in ("seg.segmentation", "pred.segmentation"):
        dim = 1 if name.startswith("seg") else 2
        assert torch.equal(dense_maps[name].argmax(dim=dim), sparse_maps[name].argmax(dim=dim)), name


def test_each_cell_takes_the_maps_of_its_most_confident_source(tiny_tasks: tuple) -> None:
    late = LateCollaboration(tiny_tasks[0])
    own, peer = random_sources(2, (4, 4), steps=2, seed=2)
    own["seg_probability"][0, :, 1, 2] = torch.tensor([0.8, 0.1, 0.1])  # the ego: background here
    peer["seg_probability"][0, :, 1, 2] = torch.tensor([0.05, 0.9, 0.05])  # the peer: class 1
    merged = late.merge_maps({}, [own, peer])
    assert merged["seg.segmentation"][0, :, 1, 2].argmax() == 1
    assert merged["seg.offset"][0, :, 1, 2].tolist() == peer["seg_offset"][0, :, 1, 2].tolist()
    centerness = torch.maximum(own["seg_centerness"], peer["seg_centerness"])
    assert torch.equal(merged["seg.centerness"], centerness)


def test_late_collaboration_sends_encoded_messages_and_keeps_the_alone_mode(tiny_tasks: tuple) -> None:
    model, _, dataset = tiny_tasks
    batch = collate([dataset[3]])
    exchange = CrateExchange(batch.altitude)
    decoded = LateCollaboration(model)(batch, exchange)
    with torch.no_grad():
        outputs = model(*frame_inputs(batch), modes=("no_collab",), exchange=None, past=batch.past)
    alone = model.decode(outputs["no_collab"])
    for ours, expected in zip(decoded["no_collab"], alone, strict=True):  # each UAV alone, decoded
        for item in dataclasses.fields(expected):
            np.testing.assert_array_equal(getattr(ours, item.name), getattr(expected, item.name), item.name)
    uavs = batch.ground_pose.shape[1]
    # One box list and one sparse map message per UAV, each charged on its N - 1 links.
    assert len(exchange.message_bytes) == 2 * uavs
    assert int(exchange.link_bytes.sum()) == (uavs - 1) * sum(exchange.message_bytes)
    header = bev_header(
        uav_id(0),
        seq=0,
        stamp_ns=0,
        pose=batch.ground_pose[0, 0].double().tolist(),
        altitude=float(batch.altitude[0, 0]),
        grid=model.grid,
        window=1,
    )
    boxes = pack_detections(detection_tensors(alone[0])).numpy()
    assert exchange.message_bytes[0] == len(codec.encode({"detections": boxes}, header))
    rsdfm = decoded["rsdfm"]
    assert len(rsdfm) == uavs
    for own, merged in zip(alone, rsdfm, strict=True):
        assert len(merged.boxes) >= min(1, len(own.boxes))
        assert bool((merged.scores[:-1] >= merged.scores[1:]).all())
        assert merged.instances is not None and merged.future_instances is not None
        assert own.instances is not None and own.future_instances is not None
        assert merged.instances.shape == own.instances.shape
        assert merged.future_instances.shape == own.future_instances.shape


def test_late_collaboration_refuses_a_faulty_link(tiny_tasks: tuple) -> None:
    from rsdfm.models.exchange import LinkFaults

    model, _, dataset = tiny_tasks
    batch = collate([dataset[0]])
    with pytest.raises(ValueError, match="ideal link"):
        LateCollaboration(model)(
            batch, CrateExchange(batch.altitude, faults=LinkFaults(loss_probability=0.5))
        )


def test_rsdfm_eval_late_reports_the_merged_results_and_their_bytes(
    tiny_tasks: tuple, tmp_path: Path, run_rsdfm
) -> None:
    model, config, _ = tiny_tasks
    checkpoint = tmp_path / "alone.pt"
    save_checkpoint(checkpoint, model, config)
    out = tmp_path / "late.json"
    args = ("eval", "--checkpoint", checkpoint, "--data", TINY_DATA, "--max-samples", 2, "--quiet")
    assert run_rsdfm(*args, "--late", "--json", out).returncode == 0
    result = json.loads(out.read_text())
    assert result["collaboration"] == "late" and "inference" not in result
    assert result["bytes_per_message"] > 0 and result["num_ego_frames"] == 2 * 5
    assert "seg" in result["methods"]["rsdfm"]["long"] and "pred" in result["methods"]["rsdfm"]["long"]
