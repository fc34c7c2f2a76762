"""`rsdfm simulate --layout aircopred`: Air-Co-Pred's layout as DHD's repository and the dataset's tables
have it (a download root holding trainval/, four UAVs as cameras of one rig, LIDAR_TOP, sweeps, 10⁷ ticks
per second, DHD's splits.py)."""

from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import numpy as np
import pytest

from rsdfm.geometry import quaternion_to_matrix, quaternion_yaw


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from rsdfm.cli import main

    out = tmp_path_factory.mktemp("aircopred") / "Air-Co-Pred"
    args = ["simulate", "--layout", "aircopred", "--out", str(out), "--scenes", "2", "--frames", "3"]
    assert main([*args, "--seed", "4", "--image-size", "160x90", "--val-fraction", "0.5", "--quiet"]) == 0
    return out


def tables(root: Path) -> dict[str, list[dict]]:
    return {p.stem: json.loads(p.read_text()) for p in (root / "trainval" / "v1.0-trainval").glob("*.json")}


def test_the_download_root_holds_trainval_with_the_folders_dhd_documents(written: Path) -> None:
    assert sorted(p.name for p in written.iterdir()) == ["trainval"]
    assert sorted(p.name for p in (written / "trainval").iterdir()) == [
        "maps",
        "samples",
        "splits.py",
        "sweeps",
        "v1.0-trainval",
    ]
    channels = ["LIDAR_TOP", "UAV_1", "UAV_2", "UAV_3", "UAV_4"]
    for folder in ("samples", "sweeps"):
        assert sorted(p.name for p in (written / "trainval" / folder).iterdir()) == channels


def test_four_uavs_are_cameras_of_one_rig_at_50_m_pitched_55_degrees(written: Path) -> None:
    t = tables(written)
    # One ego pose per sample, the same rig everywhere: (-75, -25, 50), yaw ≈ 174.9°.
    assert len(t["ego_pose"]) == len(t["sample"]) == 6
    for pose in t["ego_pose"]:
        np.testing.assert_allclose(pose["translation"], [-75, -25, 50])
        assert math.degrees(quaternion_yaw(pose["rotation"])) == pytest.approx(174.86, abs=0.01)
    by_token = {row["token"]: row for row in t["sensor"]}
    placements = {}
    for calib in t["calibrated_sensor"]:
        channel = by_token[calib["sensor_token"]]["channel"]
        if channel == "LIDAR_TOP":
            assert calib["camera_intrinsic"] == [] and calib["translation"] == [0, 0, 0]
            continue
        placements[channel] = calib["translation"]
        forward = quaternion_to_matrix(calib["rotation"])[:, 2]  # the optical axis in the rig frame
        assert math.degrees(math.asin(-forward[2])) == pytest.approx(55.0)
        # Heading to the rig's origin.
        heading = forward[:2] / np.linalg.norm(forward[:2])
        np.testing.assert_allclose(heading, -np.asarray(calib["translation"][:2]) / 25, atol=1e-9)
        # 70° horizontal field of view on the stored 160 × 90 image.
        k = np.asarray(calib["camera_intrinsic"])
        assert math.degrees(2 * math.atan(80 / k[0, 0])) == pytest.approx(70.0) and k[0, 2] == 80
    assert placements == {
        "UAV_1": [25, 0, 0],
        "UAV_2": [0, -25, 0],
        "UAV_3": [-25, 0, 0],
        "UAV_4": [0, 25, 0],
    }


def test_stamps_tick_5e6_per_keyframe_with_the_camera_and_lidar_offsets(written: Path) -> None:
    t = tables(written)
    samples = {s["token"]: s for s in t["sample"]}
    sensors = {row["token"]: row["channel"] for row in t["sensor"]}
    channel_of = {c["token"]: sensors[c["sensor_token"]] for c in t["calibrated_sensor"]}
    scene = t["scene"][0]
    stamps = []
    tok = scene["first_sample_token"]
    while tok:
        stamps.append(samples[tok]["timestamp"])
        tok = samples[tok]["next"]
    assert np.diff(stamps).tolist() == [5_000_000, 5_000_000]
    keyframes = [row for row in t["sample_data"] if row["is_key_frame"]]
    sweeps = [row for row in t["sample_data"] if not row["is_key_frame"]]
    for row in keyframes:
        offset = samples[row["sample_token"]]["timestamp"] - row["timestamp"]
        lidar = channel_of[row["calibrated_sensor_token"]] == "LIDAR_TOP"
        assert offset == (2_400_000 if lidar else 2_300_000)
        assert row["filename"].startswith("samples/")
        assert (row["width"], row["height"]) == ((0, 0) if lidar else (160, 90))
        assert row["fileformat"] == ("pcd" if lidar else "jpg")
    # One sweep of every channel between consecutive keyframes, chained between them.
    assert len(sweeps) == 2 * 2 * 5 and all(row["filename"].startswith("sweeps/") for row in sweeps)
    rows = {row["token"]: row for row in t["sample_data"]}
    for sweep in sweeps:
        before, after = rows[sweep["prev"]], rows[sweep["next"]]
        assert before["is_key_frame"] and after["is_key_frame"]
        assert before["timestamp"] < sweep["timestamp"] < after["timestamp"]
    for row in t["sample_data"]:
        assert (written / "trainval" / row["filename"]).is_file()


def test_lidar_clouds_hold_a_point_per_seen_object_in_the_rig_frame(written: Path) -> None:
    t = tables(written)
    rig = t["ego_pose"][0]
    to_world = quaternion_to_matrix(rig["rotation"])
    lidar = next(r for r in t["sample_data"] if r["is_key_frame"] and r["filename"].endswith(".pcd.bin"))
    cloud = np.fromfile(written / "trainval" / lidar["filename"], np.float32).reshape(-1, 5)
    seen = [
        a for a in t["sample_annotation"] if a["sample_token"] == lidar["sample_token"] and a["num_lidar_pts"]
    ]
    assert len(cloud) == len(seen) > 0
    world = cloud[:, :3].astype(np.float64) @ to_world.T + rig["translation"]
    centres = np.array([a["translation"] for a in seen])
    distance = np.linalg.norm(world[:, None] - centres[None], axis=2)
    np.testing.assert_allclose(distance.min(axis=1), 0, atol=1e-3)


def test_annotations_have_nuscenes_fields_only_and_dhd_style_categories(written: Path) -> None:
    t = tables(written)
    assert {"vehicle.car", "human.pedestrian.adult"} <= {c["name"] for c in t["category"]}
    assert [v["token"] for v in t["visibility"]] == ["1", "2", "3", "4"]
    tokens = {a["visibility_token"] for a in t["sample_annotation"]}
    assert tokens <= {"1", "2", "3", "4"} and len(tokens) > 1
    for annotation in t["sample_annotation"]:
        assert not {"velocity", "view_visibility", "num_views_visible"} & set(annotation)


def test_splits_py_is_dhds_form_read_as_data(written: Path) -> None:
    source = (written / "trainval" / "splits.py").read_text()
    names = {
        node.targets[0].id: node.value for node in ast.parse(source).body if isinstance(node, ast.Assign)
    }
    assert set(names) == {"train_detect", "train_track", "train", "val", "test", "mini_train", "mini_val"}
    assert ast.literal_eval(names["val"]) == ast.literal_eval(names["test"]) == ["scene-0-2"]
    assert ast.literal_eval(names["train_detect"]) == ["scene-0-1"]
    assert not (written / "trainval" / "splits.json").exists()


def test_heights_do_not_apply_to_the_rig(run_rsdfm, tmp_path: Path) -> None:
    result = run_rsdfm("simulate", "--layout", "aircopred", "--out", tmp_path / "x", "--uav-heights", "30,40")
    assert result.returncode == 2 and b"--uav-heights does not apply" in result.stderr
    assert not (tmp_path / "x").exists()
