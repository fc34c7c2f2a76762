"""Sessions of a multi-task model: each agent's instances and predicted future equal the batched eval path's,
and a replay rebuilds them bit for bit (each ego predicting from its own ring of replayed fusions)."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from conftest import TINY_DATA
from rsdfm.config import load_config
from rsdfm.data import collate, make_dataset
from rsdfm.data.tracks import instance_tracks
from rsdfm.models import build_model
from rsdfm.models.checkpoint import checkpoint_sha256, save_checkpoint
from rsdfm.models.exchange import CrateExchange
from rsdfm.models.message import uav_ids
from rsdfm.session.agent import AgentPerception
from rsdfm.session.config import SessionConfig
from rsdfm.session.demo import metrics_table, run_demo
from rsdfm.session.figures import SessionFigure
from rsdfm.session.link import InProcessLink, LinkConfig
from rsdfm.session.recording import SessionRecorder
from rsdfm.session.replay import load_network_of, read_session, replay, replay_perceptions
from rsdfm.session.runner import SessionResult, run_session
from rsdfm.session.torch_network import TorchNetwork
from rsdfm.train.evaluation import frame_inputs
from rsdfm.train.trainer import training_loss

FRAMES = 3  # tiny-tasks sees 1 past keyframe: at the third frame the ring is full and rolls


def foreground_bias(logits: torch.Tensor, fraction: float) -> float:
    """The shift of the background logit that makes ``fraction`` of the cells foreground."""
    margin = (logits[:, 0] - logits[:, 1]).flatten()
    return float(margin.quantile(fraction))


@pytest.fixture(scope="module")
def tasks_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`tiny-tasks` trained for 6 steps, its background biases then lowered so that about a fifth of the
    cells are foreground (a head this young predicts none, which would make every comparison trivial)."""
    config = load_config("tiny-tasks")
    torch.manual_seed(0)
    model = build_model(config).train()
    train_set = make_dataset(config, TINY_DATA, "train")
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for k in range(6):
        losses = training_loss(model, model, collate([train_set[k]]), config)
        optimizer.zero_grad()
        losses["total"].backward()
        optimizer.step()
    model.eval()
    batch = collate([make_dataset(config, TINY_DATA, "val")[2]])
    with torch.no_grad():
        outputs = model(*frame_inputs(batch), exchange=CrateExchange(batch.altitude), past=batch.past)[
            "rsdfm"
        ]
        model.instance_head.branches["segmentation"][-1].bias[0] -= foreground_bias(
            outputs["seg.segmentation"], 0.2
        )
        future = outputs["pred.segmentation"].transpose(1, 2).flatten(2, 3)  # [B, 2, (F + 1)·Y, X]
        model.prediction_head.segmentation.out.bias.view(-1, 2)[:, 0] -= foreground_bias(future, 0.2)
    path = tmp_path_factory.mktemp("ckpt") / "tiny-tasks.pt"
    save_checkpoint(path, model, config)
    return path


def play(checkpoint: Path, out: Path, link: LinkConfig, quant: str) -> tuple[SessionResult, Path]:
    """A live session of the val scene's first FRAMES keyframes, recorded to ``out/session.mcap``."""
    from rsdfm.models.checkpoint import model_from_checkpoint

    model, config, _ = model_from_checkpoint(checkpoint)
    dataset = make_dataset(config, TINY_DATA, "val")
    samples = [dataset[k] for k in range(FRAMES)]
    recording = out / "session.mcap"
    with SessionRecorder(
        recording, {"frames": FRAMES}, checkpoint, checkpoint_sha256(checkpoint)
    ) as recorder:
        result = run_session(
            TorchNetwork(model, config),
            samples,
            InProcessLink(uav_ids(5), link),
            recorder,
            quant=quant,
            zstd_level=3 if quant == "int8" else 0,
        )
    return result, recording


def assert_same_perception(replayed: AgentPerception, live: AgentPerception) -> None:
    for name in ("boxes", "scores", "labels", "heatmap", "instances", "future_instances", "track_ids"):
        np.testing.assert_array_equal(getattr(replayed, name), getattr(live, name), err_msg=name)
    np.testing.assert_array_equal(replayed.tracks, live.tracks)  # NaN where absent, in both
    assert replayed.peers == live.peers


def test_a_replay_rebuilds_instances_and_futures_bit_for_bit(tasks_checkpoint: Path, tmp_path: Path) -> None:
    lossy = LinkConfig(loss_probability=0.3, seed=3)
    result, recording = play(tasks_checkpoint, tmp_path, lossy, "int8")
    session = read_session(recording)
    model = load_network_of(session)
    replayed = replay_perceptions(session, model)
    assert [frame["seq"] for frame, _ in replayed] == list(range(FRAMES))
    fused_peers = set()
    for (_, perceptions), live in zip(replayed, result.frames, strict=True):
        for uav, modes in live.perceptions.items():
            for mode, perception in modes.items():
                assert_same_perception(perceptions[uav][mode], perception)
                fused_peers.add(len(perception.peers))
    assert len(fused_peers) > 1  # the link dropped some messages: the histories differ by what arrived
    found = [p for frame in result.frames for modes in frame.perceptions.values() for p in modes.values()]
    assert any(p.instances.any() for p in found) and any(len(p.track_ids) for p in found)
    # The detections document keeps its shape: the replay's equals the live one, and holds boxes only.
    live_document = json.loads(json.dumps(result.detections_json()))
    assert json.loads(json.dumps(replay(session, model))) == live_document["frames"]
    assert set(live_document["frames"][0]["uavs"]["1"]["rsdfm"]) == {"boxes", "scores", "labels", "peers"}


def test_the_session_path_predicts_what_the_batched_eval_path_predicts(
    tasks_checkpoint: Path, tmp_path: Path
) -> None:
    """Per-UAV agents, each with its own ring of fused BEVs, equal `rsdfm eval`'s batched path, whose past
    keyframes come from the dataset, for every keyframe of the scene's start."""
    result, recording = play(tasks_checkpoint, tmp_path, LinkConfig(), "f32")
    model = load_network_of(read_session(recording)).model
    config = load_config("tiny-tasks")
    dataset = make_dataset(config, TINY_DATA, "val")
    grid = model.grid
    compared = 0
    for k, frame in enumerate(result.frames):
        batch = collate([dataset[k]])
        with torch.no_grad():
            heads = model(
                *frame_inputs(batch),
                modes=("no_collab", "rsdfm"),
                exchange=CrateExchange(batch.altitude),
                past=batch.past,
            )
        for mode in ("no_collab", "rsdfm"):
            decoded = model.decode(heads[mode])
            for view, uav in enumerate(uav_ids(5)):
                live = frame.perceptions[uav][mode]
                np.testing.assert_array_equal(live.instances, decoded[view].instances)
                np.testing.assert_array_equal(live.future_instances, decoded[view].future_instances)
                ids, centres = instance_tracks(decoded[view].future_instances)
                np.testing.assert_array_equal(live.track_ids, ids)
                # Tracks in metres: the mean cell (col, row) → cell centre x = x_min + (col + ½)·res.
                expected = np.stack(
                    [
                        grid.x_min + (centres[..., 0] + 0.5) * grid.resolution,
                        grid.y_min + (centres[..., 1] + 0.5) * grid.resolution,
                    ],
                    axis=-1,
                )
                np.testing.assert_allclose(live.tracks, expected, rtol=0, atol=1e-9)
                compared += int(live.future_instances.any())
    assert compared > 0


NUMERIC_TYPES = {1: "u1", 6: "<i4", 7: "<f4"}  # foxglove.NumericType: UINT8, INT32, FLOAT32
VIEW_SCHEMAS = {"instances": "foxglove.Grid", "tracks": "foxglove.SceneUpdate"}


def grid_fields(message: dict[str, Any], rows: int) -> dict[str, np.ndarray]:
    """Every field of a `foxglove.Grid` as a ``[rows, column_count]`` array, read from its declared layout."""
    data = base64.b64decode(message["data"])
    assert len(data) == rows * message["row_stride"]
    return {
        field["name"]: np.ndarray(
            (rows, message["column_count"]),
            dtype=NUMERIC_TYPES[field["type"]],
            buffer=data,
            offset=field["offset"],
            strides=(message["row_stride"], message["cell_stride"]),
        )
        for field in message["fields"]
    }


def recorded_views(recording: Path) -> dict[tuple[str, int], dict[str, Any]]:
    """(topic, log time) → the decoded message of every `/instances` and `/tracks` channel, each checked
    against the schema its channel declares."""
    found = {}
    with open(recording, "rb") as file:
        for schema, channel, message in make_reader(file).iter_messages():
            if channel.topic.endswith(("/instances", "/tracks")):
                assert schema.name == VIEW_SCHEMAS[channel.topic.rsplit("/", 1)[1]]
                decoded = json.loads(message.data)
                jsonschema.validate(decoded, json.loads(schema.data))
                found[channel.topic, message.log_time] = decoded
    return found


def test_the_recording_shows_each_egos_instances_and_tracks(tasks_checkpoint: Path, tmp_path: Path) -> None:
    result, recording = play(tasks_checkpoint, tmp_path, LinkConfig(), "f32")
    views = recorded_views(recording)
    assert len(views) == 2 * FRAMES * 5  # both channels of every UAV in every frame
    tracked = 0
    for frame in result.frames:
        for uav, modes in frame.perceptions.items():
            live = modes["rsdfm"]  # the collaborative result, as on /uav/<id>/bev
            cells = grid_fields(views[f"/uav/{uav}/instances", frame.stamp_ns], live.instances.shape[0])
            np.testing.assert_array_equal(cells["instance"], live.instances)
            np.testing.assert_array_equal(cells["alpha"], np.where(live.instances > 0, 255, 0))
            scene = views[f"/uav/{uav}/tracks", frame.stamp_ns]
            assert [d["type"] for d in scene["deletions"]] == [1]  # ALL: the last frame's tracks go
            assert [e["id"] for e in scene["entities"]] == [f"track_{k}" for k in live.track_ids]
            for entity, track in zip(scene["entities"], live.tracks, strict=True):
                (line,) = entity["lines"]
                assert entity["frame_id"] == f"uav_{uav}" and line["type"] == 0  # LINE_STRIP
                points = np.array([[p["x"], p["y"], p["z"]] for p in line["points"]]).reshape(-1, 3)
                np.testing.assert_array_equal(points[:, :2], track[~np.isnan(track).any(axis=1)])
                assert not points[:, 2].any()
                tracked += len(points) > 1
    assert tracked > 0


def test_the_session_carries_each_egos_gt_instances_and_tracks(
    tasks_checkpoint: Path, tmp_path: Path
) -> None:
    """The GT of every ego: the dataset's present instance map, and the centres (mean cell, in metres) of
    each instance over the present and future keyframes, worked out here cell by cell."""
    result, _ = play(tasks_checkpoint, tmp_path, LinkConfig(), "f32")
    config = load_config("tiny-tasks")
    dataset, grid, past = (
        make_dataset(config, TINY_DATA, "val"),
        config.grid.long_grid,
        config.data.past_frames,
    )
    for k, frame in enumerate(result.frames):
        sample = dataset[k]
        assert frame.instance_truth is not None
        for view, uav in enumerate(uav_ids(5)):
            truth = frame.instance_truth[uav]
            np.testing.assert_array_equal(truth.instances, sample.segmentation.instance[view].numpy())
            future = sample.prediction.instance[view, past:].numpy()
            ids = sorted(set(np.unique(future).tolist()) - {0})
            assert truth.track_ids.tolist() == ids
            for track, instance in zip(truth.tracks, ids, strict=True):
                for t, ids_at in enumerate(future):
                    rows, cols = np.nonzero(ids_at == instance)
                    if len(rows) == 0:
                        assert np.isnan(track[t]).all()
                        continue
                    expected = (
                        grid.x_min + (cols.mean() + 0.5) * grid.resolution,
                        grid.y_min + (rows.mean() + 0.5) * grid.resolution,
                    )
                    np.testing.assert_allclose(track[t], expected, rtol=0, atol=1e-9)


def test_the_demo_of_a_multi_task_model_scores_and_draws_instances(
    tasks_checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    titles: list[list[str]] = []
    write = SessionFigure.write

    def spy(figure: SessionFigure, *args: Any) -> Path:
        path = write(figure, *args)
        titles.append([axes.get_title() for axes in figure.figure.axes])
        return path

    monkeypatch.setattr(SessionFigure, "write", spy)
    config = SessionConfig(
        data=str(TINY_DATA),
        split="val",
        frames=2,
        checkpoint=str(tasks_checkpoint),
        quant="f32",
        zstd_level=0,
    )
    run_demo(config, tmp_path, progress=False)
    assert len(titles) == 2
    for source in ("GT", "no collaboration", "RS-DFM"):
        assert f"UAV3 {source}: instances + tracks" in titles[0]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for row in [*metrics["uavs"].values(), metrics["all"]]:
        for mode in ("no_collab", "rsdfm"):
            long = row[mode]["long"]
            assert set(long["seg"]) >= {"IoU", "PQ"} and set(long["pred"]) >= {"IoU", "VPQ"}
            assert all(0 <= v <= 1 for task in ("seg", "pred") for v in long[task].values())
            assert "seg" not in row[mode]["short"]
    assert any(
        row[m]["long"]["seg"]["IoU"] > 0 for row in metrics["uavs"].values() for m in ("no_collab", "rsdfm")
    )
    # The printed summary has every task's long-range score, both modes, per UAV and over all egos.
    header, *rows = metrics_table(metrics).splitlines()
    titles = list(re.finditer(r"\S+ \(alone → RS-DFM\)", header))
    assert [title.group() for title in titles] == [
        f"{name} (alone → RS-DFM)" for name in ("mAP", "PQ", "VPQ")
    ]
    # Each column's values end where its title ends, the columns apart.
    values = list(re.finditer(r"(\d\.\d{3}|n/a) → (\d\.\d{3}|n/a)", rows[-1]))
    assert [value.end() for value in values] == [title.end() for title in titles]
    assert all(header[title.start() - 1] == " " for title in titles)
    label, *cells = rows[-1].split()
    printed = [float(cell) for cell in cells if cell != "→"]
    long = {mode: metrics["all"][mode]["long"] for mode in ("no_collab", "rsdfm")}
    expected = [
        value
        for pair in (
            (long["no_collab"]["mAP"], long["rsdfm"]["mAP"]),
            (long["no_collab"]["seg"]["PQ"], long["rsdfm"]["seg"]["PQ"]),
            (long["no_collab"]["pred"]["VPQ"], long["rsdfm"]["pred"]["VPQ"]),
        )
        for value in pair
    ]
    assert label == "all" and len(rows) == len(metrics["uavs"]) + 1
    assert printed == pytest.approx(expected, abs=5e-4)
