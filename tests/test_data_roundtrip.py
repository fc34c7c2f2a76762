"""Simulator → nuScenes tables → loader: what the loader reads is what the simulator rendered."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from rsdfm.data import CLASSES, TASKS, AirCoDataset, DataConfig, Sample, label_of_category
from rsdfm.data.tables import TABLES, NuScenesTables
from rsdfm.sim.nuscenes_writer import VERSION
from rsdfm.sim.simulate import Scene, SimConfig, agent_box, simulate_dataset, view_visibility
from rsdfm.sim.uavs import intrinsics_for

CONFIG = SimConfig(scenes=1, frames=4, seed=5, image_size=(128, 72), val_fraction=0.0, write_depth=True)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    simulate_dataset(root, CONFIG, progress=False)
    return root


def test_loader_reads_back_what_the_simulator_rendered(simulated) -> None:
    dataset = AirCoDataset(simulated, "train", DataConfig(min_views_visible=0), image_size=(128, 72))
    assert len(dataset) == CONFIG.frames
    for i, frame in enumerate(Scene(CONFIG, 0).frames()):
        sample = dataset[i]
        np.testing.assert_allclose(sample.cam_to_world.numpy(), np.stack(frame.cameras), atol=1e-4)
        np.testing.assert_allclose(sample.altitude.numpy(), [c[2, 3] for c in frame.cameras], atol=1e-4)
        expected = np.stack([agent_box(a) for a in frame.agents])
        got = sample.boxes.numpy()
        assert len(got) == len(expected)
        # Pair each simulated agent with the loaded box at its position (positions are distinct).
        distance = np.linalg.norm(expected[:, None, :3] - got[None, :, :3], axis=-1)
        got = got[distance.argmin(axis=1)]
        np.testing.assert_allclose(got[:, :6], expected[:, :6], atol=1e-4)
        yaw_error = np.angle(np.exp(1j * (got[:, 6] - expected[:, 6])))
        assert np.abs(yaw_error).max() < 1e-4
        np.testing.assert_allclose(got[:, 7:], expected[:, 7:], atol=1e-4)
        labels = sorted(label_of_category(a.category) for a in frame.agents)
        assert sorted(sample.labels.tolist()) == labels
        views = sorted(view_visibility(frame.views, a.agent_id)[1] for a in frame.agents)
        assert sorted(sample.num_views_visible.tolist()) == views
        rendered = np.stack([v.image for v in frame.views]).astype(np.float32) / 255
        loaded = sample.images.permute(0, 2, 3, 1).numpy()
        assert np.abs(rendered - loaded).mean() < 0.03  # JPEG
        for k, view in enumerate(frame.views):
            image = dataset.scenes[0].image_paths[i][k]
            depth_png = simulated / "depth" / image.parent.name / f"{image.stem}.png"
            centimetres = np.asarray(Image.open(depth_png)).astype(np.float64)
            np.testing.assert_allclose(centimetres / 100, np.minimum(view.depth, 655.35), atol=0.0051)


def assert_samples_equal(a: Sample, b: Sample) -> None:
    """Every field of two samples holds the same value (tensors bit for bit, the targets' too, NaN where
    the other has NaN: the flow of an instance new at a step is unknown)."""
    for field in dataclasses.fields(a):
        value, other = getattr(a, field.name), getattr(b, field.name)
        if dataclasses.is_dataclass(value):
            assert_samples_equal(value, other)
        elif isinstance(value, torch.Tensor):
            # Same dtype, and every value equal.
            torch.testing.assert_close(value, other, rtol=0, atol=0, equal_nan=True, msg=field.name)
        else:
            assert value == other, field.name


def test_samples_do_not_depend_on_the_tables_row_order_or_layout(simulated, tmp_path) -> None:
    tables = NuScenesTables(simulated)
    copy = tmp_path / "copy"
    (copy / VERSION).mkdir(parents=True)
    rng = np.random.default_rng(9)
    for name in TABLES:
        rows = tables.tables[name]
        shuffled = [rows[i] for i in rng.permutation(len(rows))]
        with open(copy / VERSION / f"{name}.json", "w") as f:
            json.dump(shuffled, f, indent=2)
    shutil.copytree(simulated / "samples", copy / "samples")
    shutil.copy(simulated / "splits.json", copy / "splits.json")
    again = NuScenesTables(copy)
    for name in ("sample", "sample_data", "sample_annotation", "ego_pose", "instance"):
        assert again.tables[name] != tables.tables[name], f"{name} kept its order"
    for name in TABLES:
        by_token = sorted(again.tables[name], key=lambda row: row["token"])
        assert by_token == sorted(tables.tables[name], key=lambda row: row["token"]), name
    original, reordered = (AirCoDataset(root, "train", tasks=TASKS) for root in (simulated, copy))
    assert len(original) == len(reordered) == CONFIG.frames
    for i in range(len(original)):
        assert_samples_equal(original[i], reordered[i])


def test_resized_intrinsics_are_those_the_simulator_renders_at_that_size(simulated) -> None:
    """Pixel corners at integers (rsdfm.geometry): scaling by s and cropping is exactly diag(s)·K − offset,
    so loading a 128 × 72 render at 64 × 36, or at 64 × 32 (then cropped 2 rows top and bottom), gives the K
    the simulator uses to render at that size directly."""
    for size in ((64, 36), (64, 32)):
        sample = AirCoDataset(simulated, "train", DataConfig(min_views_visible=0), image_size=size)[0]
        expected = np.broadcast_to(intrinsics_for(*size), sample.intrinsics.shape)
        np.testing.assert_allclose(sample.intrinsics.numpy(), expected, rtol=1e-6)


def test_every_sample_has_every_camera_and_categories_are_nuscenes_names(simulated) -> None:
    tables = NuScenesTables(simulated)
    channels = sorted(s["channel"] for s in tables.tables["sensor"])
    assert channels == [f"UAV_{k}" for k in range(1, 6)]
    per_sample: dict[str, int] = {}
    for row in tables.tables["sample_data"]:
        per_sample[row["sample_token"]] = per_sample.get(row["sample_token"], 0) + 1
        assert row["filename"].startswith("samples/UAV_")
    assert set(per_sample.values()) == {5} and len(per_sample) == CONFIG.frames
    names = {c["name"] for c in tables.tables["category"]}
    assert {label_of_category(n) for n in names} == set(range(len(CLASSES)))
    timestamps = sorted(s["timestamp"] for s in tables.tables["sample"])
    assert set(np.diff(timestamps).tolist()) == {500_000}  # 2 Hz keyframes


def test_simulation_is_deterministic_for_a_seed(simulated, tmp_path) -> None:
    simulate_dataset(tmp_path, CONFIG, progress=False)
    for name in ("sample_annotation", "ego_pose", "sample_data"):
        a = (simulated / VERSION / f"{name}.json").read_bytes()
        b = (tmp_path / VERSION / f"{name}.json").read_bytes()
        assert a == b
