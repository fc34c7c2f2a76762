"""The multi-task model: seg and pred heads on the fused BEV, the past keyframes through the same network and
exchange without gradients, batches equal their frames, and the session's ring equals the dataset's past."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from conftest import TINY_DATA
from rsdfm.config import load_config
from rsdfm.data import Batch, collate, make_dataset
from rsdfm.models import build_model
from rsdfm.models.exchange import CrateExchange
from rsdfm.models.heads.prediction import temporal_input
from rsdfm.session.agent import FusedHistory
from rsdfm.train.evaluation import frame_inputs

MODES = ("no_collab", "rsdfm")


@pytest.fixture(scope="module")
def setup() -> tuple:
    """An untrained tiny multi-task model with 2 past keyframes, and the val scene's first 4 samples."""
    config = load_config("tiny-tasks", ("data.past_frames=2",))
    torch.manual_seed(0)
    model = build_model(config).eval()
    dataset = make_dataset(config, TINY_DATA, "val")
    return config, model, [dataset[k] for k in range(4)]


def run(model: torch.nn.Module, batch: Batch, past: object = "batch") -> dict[str, dict[str, torch.Tensor]]:
    with torch.no_grad():
        return model(
            *frame_inputs(batch),
            modes=MODES,
            exchange=CrateExchange(batch.altitude),
            past=batch.past if past == "batch" else past,
        )


def test_outputs_of_every_task_and_their_shapes(setup: tuple) -> None:
    config, model, samples = setup
    outputs = run(model, collate(samples[3:4]))["rsdfm"]
    rows, cols = model.grid.shape
    future = config.data.future_frames + 1
    expected = {
        "heatmap": (5, 3, rows, cols),
        "seg.segmentation": (5, 2, rows, cols),
        "seg.centerness": (5, 1, rows, cols),
        "seg.offset": (5, 2, rows, cols),
        "pred.segmentation": (5, future, 2, rows, cols),
        "pred.flow": (5, future, 2, rows, cols),
    }
    for name, shape in expected.items():
        assert tuple(outputs[name].shape) == shape, name
    decoded = model.decode(outputs)
    assert len(decoded) == 5 and decoded[0].instances.shape == (rows, cols)
    assert decoded[0].future_instances.shape == (future, rows, cols)


def test_a_detection_only_model_has_no_other_heads_or_outputs() -> None:
    model = build_model(load_config("tiny")).eval()
    assert model.instance_head is None and model.prediction_head is None
    assert not any(name.startswith(("instance_head", "prediction_head")) for name in model.state_dict())
    with pytest.raises(ValueError, match="lacks seg"):
        model.postprocessor.decode_instances({}, np.zeros((0, 1, 1), np.int64))


def test_a_batch_equals_its_frames_one_at_a_time_for_every_head(setup: tuple) -> None:
    """Frames 0 (no past keyframe), 1 (one) and 3 (both) in one batch give what three B = 1 calls give."""
    _, model, samples = setup
    chosen = [samples[0], samples[1], samples[3]]
    batched = run(model, collate(chosen))
    assert collate(chosen).past.valid.tolist() == [[False, False], [False, True], [True, True]]
    for b, sample in enumerate(chosen):
        single = run(model, collate([sample]))
        for mode in MODES:
            for name, maps in single[mode].items():
                torch.testing.assert_close(
                    maps, batched[mode][name][5 * b : 5 * (b + 1)], atol=1e-5, rtol=1e-5, msg=name
                )


def test_keyframes_before_the_scene_are_the_present_repeated(setup: tuple) -> None:
    """At the scene's first keyframe both past entries are invalid: the prediction is the one made with no
    past at all, bit for bit; once the past exists, it changes the prediction."""
    _, model, samples = setup
    first, later = collate(samples[:1]), collate(samples[3:4])
    for mode in MODES:
        for name in ("pred.segmentation", "pred.flow"):
            assert torch.equal(run(model, first)[mode][name], run(model, first, past=None)[mode][name])
        with_past, without = run(model, later)[mode], run(model, later, past=None)[mode]
        assert not torch.equal(with_past["pred.flow"], without["pred.flow"])


def test_gradients_flow_through_the_present_keyframe_only(setup: tuple) -> None:
    config, _, samples = setup
    torch.manual_seed(0)
    model = build_model(config).train()
    batch = collate(samples[3:4])
    images = batch.images.clone().requires_grad_(True)
    past_images = batch.past.images.clone().requires_grad_(True)
    past = dataclasses.replace(batch.past, images=past_images)
    outputs = model(
        images, *frame_inputs(batch)[1:], modes=("rsdfm",), exchange=CrateExchange(batch.altitude), past=past
    )
    present_grad, past_grad = torch.autograd.grad(
        outputs["rsdfm"]["pred.flow"].sum(), (images, past_images), allow_unused=True
    )
    assert present_grad is not None and present_grad.abs().sum() > 0
    assert past_grad is None


def test_the_sessions_ring_repeats_the_oldest_keyframe_as_the_dataset_does(setup: tuple) -> None:
    """An ego's FusedHistory over the scene's first keyframes (fed what the batched path fuses at each) gives
    the prediction the batched path makes from the dataset's past keyframes, which repeat the oldest."""
    config, model, samples = setup
    grid = model.grid
    for mode in MODES:
        history = FusedHistory(config.data.past_frames)
        for sample in samples:
            batch = collate([sample])
            with torch.no_grad():
                fused = model.fuse_views(*frame_inputs(batch), (mode,), CrateExchange(batch.altitude))[mode]
                batched = run(model, batch)[mode]
                ego = 2
                pose = tuple(float(v) for v in batch.ground_pose[0, ego].double())
                window = history.window(fused[ego : ego + 1], pose)
                ring = model.predict(temporal_input(window, config.data.past_frames, grid))
            history.advance()
            for name, maps in ring.items():
                torch.testing.assert_close(maps[0], batched[name][ego], atol=1e-5, rtol=1e-5, msg=name)
