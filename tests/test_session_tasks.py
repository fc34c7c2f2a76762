"""Sessions of a multi-task model: each agent's instances and predicted future equal the batched eval path's,
and a replay rebuilds them bit for bit (each ego predicting from its own ring of replayed fusions)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from rsdfm.config import load_config
from rsdfm.data import collate, make_dataset
from rsdfm.models import build_model
from rsdfm.models.checkpoint import checkpoint_sha256, save_checkpoint
from rsdfm.models.exchange import CrateExchange
from rsdfm.models.heads.prediction import instance_tracks
from rsdfm.session.agent import Perception
from rsdfm.session.link import InProcessLink, LinkConfig
from rsdfm.session.recording import SessionRecorder
from rsdfm.session.replay import load_checkpoint_of, read_session, replay, replay_perceptions
from rsdfm.session.runner import SessionResult, run_session, uav_ids
from rsdfm.train.evaluation import frame_inputs
from rsdfm.train.trainer import training_loss

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "airco-tiny"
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
    train_set = make_dataset(config, FIXTURE, "train")
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for k in range(6):
        losses = training_loss(model, model, collate([train_set[k]]), config)
        optimizer.zero_grad()
        losses["total"].backward()
        optimizer.step()
    model.eval()
    batch = collate([make_dataset(config, FIXTURE, "val")[2]])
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
    dataset = make_dataset(config, FIXTURE, "val")
    samples = [dataset[k] for k in range(FRAMES)]
    recording = out / "session.mcap"
    with SessionRecorder(
        recording, {"frames": FRAMES}, checkpoint, checkpoint_sha256(checkpoint)
    ) as recorder:
        result = run_session(
            model.eval(),
            samples,
            InProcessLink(uav_ids(5), link),
            recorder,
            quant=quant,
            zstd_level=3 if quant == "int8" else 0,
        )
    return result, recording


def assert_same_perception(replayed: Perception, live: Perception) -> None:
    for name in ("boxes", "scores", "labels", "heatmap", "instances", "future_instances", "track_ids"):
        np.testing.assert_array_equal(getattr(replayed, name), getattr(live, name), err_msg=name)
    np.testing.assert_array_equal(replayed.tracks, live.tracks)  # NaN where absent, in both
    assert replayed.peers == live.peers


def test_a_replay_rebuilds_instances_and_futures_bit_for_bit(tasks_checkpoint: Path, tmp_path: Path) -> None:
    lossy = LinkConfig(loss_probability=0.3, seed=3)
    result, recording = play(tasks_checkpoint, tmp_path, lossy, "int8")
    session = read_session(recording)
    model = load_checkpoint_of(session)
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
    model = load_checkpoint_of(read_session(recording))
    config = load_config("tiny-tasks")
    dataset = make_dataset(config, FIXTURE, "val")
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
            instances = model.decode_instances(heads[mode])
            future = model.decode_future(heads[mode], instances)
            for view, uav in enumerate(uav_ids(5)):
                live = frame.perceptions[uav][mode]
                np.testing.assert_array_equal(live.instances, instances[view].ids.numpy())
                np.testing.assert_array_equal(live.future_instances, future[view].numpy())
                ids, centres = instance_tracks(future[view])
                np.testing.assert_array_equal(live.track_ids, ids.numpy())
                # Tracks in metres: the mean cell (col, row) → cell centre x = x_min + (col + ½)·res.
                expected = np.stack(
                    [
                        grid.x_min + (centres[..., 0].numpy() + 0.5) * grid.resolution,
                        grid.y_min + (centres[..., 1].numpy() + 0.5) * grid.resolution,
                    ],
                    axis=-1,
                )
                np.testing.assert_allclose(live.tracks, expected, rtol=0, atol=1e-9)
                compared += int(live.future_instances.any())
    assert compared > 0
