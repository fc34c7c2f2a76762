"""The loader on tables like Air-Co-Pred's, made from our fixture: the same tables without our extra
annotation fields, a LIDAR_TOP sensor beside the cameras, and the camera channels renamed UAV_1_1 … (the
names DHD's early config used; the released data has UAV_1 … UAV_4, as ``fixtures/aircopred-tiny``, which
``test_data_aircopred_layout.py`` reads): channel names and their count come from the tables."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import TINY_DATA
from rsdfm.data import AirCoDataset, DataConfig
from rsdfm.data.stats import dataset_statistics

RENAMED = {"UAV_1": "UAV_1_1", "UAV_2": "UAV_1_2", "UAV_3": "UAV_1_3", "UAV_4": "UAV_2", "UAV_5": "UAV_3"}


@pytest.fixture(scope="module")
def aircopred_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("aircopred")
    tables = {p.stem: json.loads(p.read_text()) for p in (TINY_DATA / "v1.0-trainval").glob("*.json")}
    for row in tables["sample_annotation"]:
        for extra in ("velocity", "num_views_visible", "view_visibility"):
            del row[extra]
    for row in tables["sensor"]:
        row["channel"] = RENAMED[row["channel"]]
    tables["sensor"].append({"token": "lidar", "channel": "LIDAR_TOP", "modality": "lidar"})
    tables["calibrated_sensor"].append(
        {
            "token": "lidar-calib",
            "sensor_token": "lidar",
            "translation": [0, 0, 0],
            "rotation": [1, 0, 0, 0],
            "camera_intrinsic": [],
        }
    )
    first_ego = tables["ego_pose"][0]["token"]
    for sample in tables["sample"]:
        tables["sample_data"].append(
            {
                "token": f"lidar-{sample['token']}",
                "sample_token": sample["token"],
                "ego_pose_token": first_ego,
                "calibrated_sensor_token": "lidar-calib",
                "timestamp": sample["timestamp"],
                "fileformat": "pcd",
                "is_key_frame": True,
                "height": 0,
                "width": 0,
                "filename": "samples/LIDAR_TOP/none.pcd.bin",
                "prev": "",
                "next": "",
            }
        )
    (root / "v1.0-trainval").mkdir()
    for name, rows in tables.items():
        (root / "v1.0-trainval" / f"{name}.json").write_text(json.dumps(rows))
    shutil.copytree(TINY_DATA / "samples", root / "samples")
    return root


def test_cameras_are_read_in_natural_order_and_lidar_is_ignored(aircopred_root: Path) -> None:
    dataset = AirCoDataset(aircopred_root, "all")
    assert dataset.cameras == ("UAV_1_1", "UAV_1_2", "UAV_1_3", "UAV_2", "UAV_3")
    assert dataset[0].images.shape[0] == 5


def test_missing_fields_fall_back_to_finite_differences_and_projection(aircopred_root: Path) -> None:
    config = DataConfig(min_views_visible=0)
    ours = AirCoDataset(TINY_DATA, "all", config)
    theirs = AirCoDataset(aircopred_root, "all", config)
    i = len(ours) // 2
    a, b = ours[i], theirs[i]
    np.testing.assert_allclose(a.boxes[:, :7].numpy(), b.boxes[:, :7].numpy(), atol=1e-5)
    # Velocity from the neighbouring keyframes agrees with the simulator's exact value.
    speed_error = np.linalg.norm(a.boxes[:, 7:].numpy() - b.boxes[:, 7:].numpy(), axis=1)
    assert np.median(speed_error) < 0.1
    # Without rendered visibility, a box counts for every camera whose image holds its centre.
    assert np.all(b.num_views_visible.numpy() >= 0) and b.num_views_visible.max() == 5
    assert np.mean(b.num_views_visible.numpy() >= a.num_views_visible.numpy()) > 0.9


def test_dataset_statistics_run_without_per_view_visibility(aircopred_root: Path) -> None:
    stats = dataset_statistics(aircopred_root)
    assert stats["images"] == 5 * stats["samples"]
    assert sum(stats["occlusion_within_single_view"]["counts"]) > 0
