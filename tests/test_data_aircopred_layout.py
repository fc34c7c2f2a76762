"""The loader on Air-Co-Pred's exact layout (``fixtures/aircopred-tiny``, from ``rsdfm simulate --layout
aircopred``): the download root or its trainval/, DHD's splits.py, the shared rig's geometry, the 10⁷-tick
stamps, DHD's visibility rule, the category map, the crop, and the DHD protocol's rig-frame GT.

Expected values come from the raw tables with the test's own arithmetic, not from the loader's helpers."""

from __future__ import annotations

import json
import logging
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from rsdfm.data import AirCoDataset, DataConfig, GridConfig, collate
from rsdfm.data.ground_truth import ego_ground_truth
from rsdfm.errors import InputError, UsageError

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "aircopred-tiny"
TRAINVAL = FIXTURE / "trainval"
GRID = GridConfig(half_extent=50.0, resolution=1.0, short_half_extent=25.0)


def raw_tables(root: Path = TRAINVAL) -> dict[str, dict[str, dict]]:
    """Every table of the fixture by token."""
    return {
        p.stem: {row["token"]: row for row in json.loads(p.read_text())}
        for p in (root / "v1.0-trainval").glob("*.json")
    }


def quaternion_matrix(q: list[float]) -> np.ndarray:
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def transform(row: dict) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = quaternion_matrix(row["rotation"]), row["translation"]
    return out


def raw_cameras(t: dict, sample_token: str) -> dict[str, tuple[np.ndarray, np.ndarray, tuple[int, int]]]:
    """channel → (camera → world, K, (W, H)) of a sample's keyframe images, from the raw rows."""
    channels = {s["token"]: s["channel"] for s in t["sensor"].values()}
    out = {}
    for row in t["sample_data"].values():
        if (
            row["sample_token"] != sample_token
            or not row["is_key_frame"]
            or not row["filename"].endswith(".jpg")
        ):
            continue
        calib = t["calibrated_sensor"][row["calibrated_sensor_token"]]
        pose = transform(t["ego_pose"][row["ego_pose_token"]]) @ transform(calib)
        out[channels[calib["sensor_token"]]] = (
            pose,
            np.asarray(calib["camera_intrinsic"]),
            (row["width"], row["height"]),
        )
    return dict(sorted(out.items()))


@pytest.fixture(scope="module")
def val() -> AirCoDataset:
    return AirCoDataset(
        FIXTURE, "val", DataConfig(past_frames=1, future_frames=2), grid=GRID, tasks=("det", "seg", "pred")
    )


def test_the_download_root_and_its_trainval_read_the_same_tables(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="rsdfm.data"):
        from_root = AirCoDataset(FIXTURE, "val")
        from_trainval = AirCoDataset(TRAINVAL, "val")
    assert from_root.table_dir == from_trainval.table_dir == TRAINVAL / "v1.0-trainval"
    assert from_root.split_file == TRAINVAL / "splits.py"  # DHD's form, read as data
    assert [s.name for s in from_root.scenes] == ["scene-0-2"]
    torch.testing.assert_close(from_root[3].images, from_trainval[3].images)
    lines = [r.getMessage() for r in caplog.records]
    assert any(line.startswith(f"read {TRAINVAL / 'v1.0-trainval'}: 1 scenes") for line in lines)
    assert any("keyframes every 0.5 s (inferred: 100ns ticks" in line for line in lines)


def test_four_uavs_each_50_m_up_and_55_degrees_down(val: AirCoDataset) -> None:
    sample = val[0]
    assert val.cameras == ("UAV_1", "UAV_2", "UAV_3", "UAV_4") and sample.images.shape[0] == 4
    np.testing.assert_allclose(sample.altitude.numpy(), 50.0, atol=1e-4)
    for cam_to_world in sample.cam_to_world.numpy():
        axis = cam_to_world[:3, 2]
        assert math.degrees(math.asin(-axis[2])) == pytest.approx(55.0, abs=1e-3)
    # Each UAV's ground frame is under its own camera, heading along its optical axis: the four face the
    # rig's centre from its four sides.
    t = raw_tables()
    for (pose, _, _), ground in zip(
        raw_cameras(t, val.scenes[0].sample_tokens[0]).values(), sample.ground_pose.numpy(), strict=True
    ):
        np.testing.assert_allclose(ground[:2], pose[:2, 3], atol=1e-4)
        assert ground[2] == pytest.approx(math.atan2(pose[1, 2], pose[0, 2]), abs=1e-5)


def test_the_gt_of_each_ego_is_the_fixtures_boxes_in_its_frame(val: AirCoDataset) -> None:
    i = 4
    batch = collate([val[i]])
    gt_boxes, _ = ego_ground_truth(batch, GRID.long_grid)
    t = raw_tables()
    sample_token = val.scenes[0].sample_tokens[i]
    cameras = raw_cameras(t, sample_token)
    annotations = [a for a in t["sample_annotation"].values() if a["sample_token"] == sample_token]
    centres = np.array([a["translation"] for a in annotations])

    def in_image(pose: np.ndarray, k: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        cam = (centres - pose[:3, 3]) @ pose[:3, :3]
        uv = cam[:, :2] / cam[:, 2:] @ k[:2, :2].T + k[:2, 2]
        return (
            (cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < size[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < size[1])
        )

    seen = np.any([in_image(*camera) for camera in cameras.values()], axis=0)
    for ego, (pose, _, _) in enumerate(cameras.values()):
        heading = math.atan2(pose[1, 2], pose[0, 2])
        c, s = math.cos(heading), math.sin(heading)
        local = (centres[:, :2] - pose[:2, 3]) @ np.array([[c, -s], [s, c]])
        inside = seen & (np.abs(local) < 50).all(axis=1)
        expected = np.sort(local[inside][:, 0])
        got = np.sort(gt_boxes[ego][:, 0].numpy())
        assert len(expected) > 3
        np.testing.assert_allclose(got, expected, atol=1e-3)


def test_boxes_projected_through_the_loaders_cameras_land_on_the_objects_in_its_cropped_images() -> None:
    from rsdfm.sim.nuscenes_writer import AIRCOPRED_LAYOUT
    from rsdfm.sim.simulate import Scene, SimConfig

    config = DataConfig(image_crop="top")  # 1600×900 → 240×135, the bottom 112 rows (DHD's top crop)
    dataset = AirCoDataset(FIXTURE, "train", config, image_size=(240, 112))
    sample = dataset[0]
    # The simulator's own render of that keyframe, with the id of the object at every pixel.
    scene = Scene(SimConfig(scenes=2, frames=1, seed=7, layout=AIRCOPRED_LAYOUT), 0)
    frame = next(scene.frames())
    offset = np.array([*AIRCOPRED_LAYOUT.world_offset, 0.0])
    agents = np.array([[a.x, a.y] for a in frame.agents]) + offset[:2]
    hits, misses = 0, 0
    for k, view in enumerate(frame.views):
        world_to_cam = np.linalg.inv(sample.cam_to_world[k].double().numpy())
        intrinsics = sample.intrinsics[k].double().numpy()
        image = sample.images[k].permute(1, 2, 0).numpy()
        for box in sample.boxes.double().numpy():
            nearest = np.linalg.norm(agents - box[:2], axis=1).argmin()
            assert np.linalg.norm(agents[nearest] - box[:2]) < 1e-3
            agent = frame.agents[nearest].agent_id
            if (
                view.visible.get(agent, 0) < 0.9 * view.unoccluded.get(agent, 1)
                or view.visible.get(agent, 0) < 200
            ):
                continue  # only objects this camera sees almost whole
            cam = world_to_cam @ np.append(box[:3], 1.0)
            u, v = cam[:2] / cam[2] @ intrinsics[:2, :2].T + intrinsics[:2, 2]
            if not (0 <= u < 240 and 0 <= v < 112):
                continue
            # Back through the crop (scale 0.15, 23 rows cut) to the stored 1600×900 render.
            row, col = int((v + 23) / 0.15), int(u / 0.15)
            hit = view.instance[row, col] == agent
            hits, misses = hits + hit, misses + (not hit)
            if hit:  # and the loader's pixel there is the render's, resized
                np.testing.assert_allclose(image[int(v), int(u)], view.image[row, col] / 255, atol=0.25)
    assert hits >= 5 and misses <= 0.1 * (hits + misses)


def test_windows_hold_the_keyframes_at_the_inferred_interval(val: AirCoDataset) -> None:
    assert val.keyframe_interval_s == pytest.approx(0.5)
    assert np.diff(val.scenes[0].timestamps_us).tolist() == [500_000] * 6  # 5·10⁶ ticks of 100 ns
    t = raw_tables()
    # Velocities from neighbouring annotations at that interval: urban speeds, not a tenth of them.
    moving = [np.hypot(*b[7:9]) for b in val[3].boxes.numpy() if np.hypot(*b[7:9]) > 0.5]
    assert moving and 3.0 < max(moving) < 20.0
    i = 2
    sample = val[i]
    assert sample.prediction is not None and sample.past is not None
    # The past input is keyframe i − 1, its images the dataset's own of that keyframe.
    torch.testing.assert_close(sample.past.images[0], val[i - 1].images)
    # Step s of the window (i − 1 … i + 2) holds keyframe i − 1 + s: each instance's centre is the
    # annotated centre of one of that keyframe's vehicles, in the present ground frame of UAV 0.
    pose = sample.ground_pose[0].double().numpy()
    c, s = math.cos(pose[2]), math.sin(pose[2])
    vehicles = {c_["token"] for c_ in t["category"].values() if c_["name"].startswith("vehicle")}
    for step in range(4):
        token = val.scenes[0].sample_tokens[i - 1 + step]
        centres = np.array(
            [
                a["translation"][:2]
                for a in t["sample_annotation"].values()
                if a["sample_token"] == token
                and t["instance"][a["instance_token"]]["category_token"] in vehicles
            ]
        )
        local = (centres - pose[:2]) @ np.array([[c, -s], [s, c]])
        ids = sample.prediction.instance[0, step].numpy()
        xs, ys = GRID.long_grid.cell_centres()
        for instance in set(np.unique(ids)) - {0}:
            rows, cols = np.nonzero(ids == instance)
            if len(rows) < 4 or {0, 99} & {*rows.tolist(), *cols.tolist()}:
                continue  # cut by the grid's edge
            centre = np.array([xs[cols].mean(), ys[rows].mean()])
            assert np.linalg.norm(local - centre, axis=1).min() < 1.0


def test_dhd_visibility_drops_level_1_vehicles_unless_seen_earlier(tmp_path: Path) -> None:
    root = copy_fixture(tmp_path)
    path = root / "trainval" / "v1.0-trainval" / "sample_annotation.json"
    rows = json.loads(path.read_text())
    by_token = {r["token"]: r for r in rows}
    dataset = AirCoDataset(root, "val", DataConfig(visibility="dhd", past_frames=1), tasks=("det",))
    present = dataset.scenes[0].sample_tokens[3]
    # Two vehicles at keyframe 3 with an annotation at keyframe 2: one made level 1 at both (never seen:
    # dropped), one level 1 now but level 3 before (seen earlier: kept).
    at_present = [r for r in rows if r["sample_token"] == present and r["prev"] and "translation" in r]
    hidden, remembered = at_present[0], at_present[1]
    hidden["visibility_token"] = by_token[hidden["prev"]]["visibility_token"] = "1"
    remembered["visibility_token"], by_token[remembered["prev"]]["visibility_token"] = "1", "3"
    path.write_text(json.dumps(rows))
    dhd = AirCoDataset(root, "val", DataConfig(visibility="dhd", past_frames=1), tasks=("det",))
    kept = dhd[3].boxes[:, :2].double().numpy()

    def is_kept(row: dict) -> bool:
        return bool(np.linalg.norm(kept - row["translation"][:2], axis=1).min() < 1e-3)

    assert not is_kept(hidden) and is_kept(remembered)
    # Every annotation of the keyframe is kept exactly when its level is 2–4 now or was before.
    for row in (r for r in rows if r["sample_token"] == present):
        before = by_token.get(row["prev"], {}).get("visibility_token", "0")
        assert is_kept(row) == (int(row["visibility_token"]) >= 2 or int(before) >= 2)


def test_dhd_targets_hold_no_track_first_seen_after_the_present_and_fiery_does(tmp_path: Path) -> None:
    root = copy_fixture(tmp_path)
    tables_dir = root / "trainval" / "v1.0-trainval"
    rows = json.loads((tables_dir / "sample_annotation.json").read_text())
    instances = json.loads((tables_dir / "instance.json").read_text())
    categories = {c["token"]: c["name"] for c in json.loads((tables_dir / "category.json").read_text())}
    config = DataConfig(past_frames=1, future_frames=2, min_views_visible=0)
    dataset = AirCoDataset(root, "val", config, grid=GRID, tasks=("seg", "pred"))
    tokens = dataset.scenes[0].sample_tokens
    # A vehicle annotated from keyframe 0 to 4: drop its annotations up to the present (keyframe 2), so that
    # it first appears at keyframe 3, a future step of sample 2's window.
    by_token = {r["token"]: r for r in rows}
    chains = {}
    for inst in instances:
        chain, tok = [], inst["first_annotation_token"]
        while tok:
            chain.append(by_token[tok])
            tok = by_token[tok]["next"]
        chains[inst["token"]] = (inst, chain)
    inst, chain = next(
        (inst, chain)
        for inst, chain in chains.values()
        if categories[inst["category_token"]].startswith("vehicle")
        and [tokens.index(a["sample_token"]) for a in chain if a["sample_token"] in tokens][:5]
        == [0, 1, 2, 3, 4]
        and max(abs(v) for v in np.subtract(chain[3]["translation"][:2], [-75, -25])) < 20
    )
    chain[3]["visibility_token"] = chain[4]["visibility_token"] = "4"  # well seen once it is there
    dropped = {a["token"] for a in chain[:3]}
    rows = [r for r in rows if r["token"] not in dropped]
    chain[3]["prev"] = ""
    inst["first_annotation_token"], inst["nbr_annotations"] = chain[3]["token"], len(chain) - 3
    (tables_dir / "sample_annotation.json").write_text(json.dumps(rows))
    (tables_dir / "instance.json").write_text(json.dumps(instances))

    def future_only_ids(visibility: str) -> int:
        sample = AirCoDataset(
            root, "val", config.replace(visibility=visibility), grid=GRID, tasks=("seg", "pred")
        )[2]
        assert sample.prediction is not None
        ids = sample.prediction.instance.numpy()  # [N, T, Y, X], T = 1 past + present + 2 future
        return len(set(np.unique(ids[:, 2:])) - set(np.unique(ids[:, :2])))

    assert future_only_ids("any_view") >= 1  # FIERY's loader: every visible vehicle of every keyframe
    assert future_only_ids("dhd") == 0  # PowerBEV's and DHD's: only tracks seen by the present


def test_dhds_track_refinement_fills_missed_keyframes_and_freezes_jitter() -> None:
    from rsdfm.data.targets import refine_tracks

    def box(x: float, y: float) -> np.ndarray:
        return np.array([x, y, 0.8, 1.8, 4.5, 1.5, 0.3, 0.0, 0.0])

    def step(*rows: tuple[int, float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (
            np.array([r[0] for r in rows], np.int64),
            np.stack([box(r[1], r[2]) for r in rows]) if rows else np.zeros((0, 9)),
            np.zeros(len(rows), np.int64),
        )

    # Track 1 jitters (0.6 m, then 0.9 m in y from the frozen box: still jitter), then moves 3 m; track 2
    # misses keyframe 2 and is gone after keyframe 3; the last step lies past the scene's end.
    window = [
        step((1, 0.0, 0.0)),
        step((1, 0.6, 0.0), (2, 10.0, 5.0)),
        step((1, 0.2, 0.9)),
        step((1, 3.2, 0.9), (2, 14.0, 5.0)),
        step((1, 6.2, 0.9)),
        step(),
    ]
    valid = np.array([True, True, True, True, True, False])
    refined = refine_tracks(window, valid)
    positions = [{int(t): tuple(b[:2]) for t, b in zip(ids, boxes, strict=True)} for ids, boxes, _ in refined]
    assert [p[1] for p in positions[:5]] == [(0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (3.2, 0.9), (6.2, 0.9)]
    assert [p.get(2) for p in positions[:5]] == [None, (10.0, 5.0), (10.0, 5.0), (14.0, 5.0), (14.0, 5.0)]
    assert positions[5] == {}


def test_the_category_map_keeps_what_it_maps_and_reports_the_rest(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="rsdfm.data"):
        mapped = AirCoDataset(FIXTURE, "val", DataConfig(category_map={"*vehicle*": "vehicle"}))
    reports = [r.getMessage() for r in caplog.records if "category_map" in r.getMessage()]
    counts = mapped.unmapped_categories
    assert reports == [
        "categories no data.category_map pattern matches, left out of split 'val' of "
        f"{TRAINVAL / 'splits.py'}: human.pedestrian.adult {counts['human.pedestrian.adult']}, "
        f"human.pedestrian.child {counts['human.pedestrian.child']}"
    ]
    assert set(mapped.unmapped_categories) == {"human.pedestrian.adult", "human.pedestrian.child"}
    assert all(mapped.unmapped_categories.values())
    assert all((mapped[i].labels == 0).all() for i in range(len(mapped)))
    # The default (nuScenes' names) maps every category the layout has.
    default = AirCoDataset(FIXTURE, "val")
    assert not default.unmapped_categories
    assert any((default[i].labels == 2).any() for i in range(len(default)))
    with pytest.raises(ValueError, match="vehicle, bicycle, pedestrian or null"):
        DataConfig(category_map={"*car*": "car"})


def test_dhds_top_crop_gives_dhds_intrinsics() -> None:
    # 900×1600 scaled by 0.3 to 270×480, 46 rows cut from the top: DHD's update_intrinsics.
    dataset = AirCoDataset(FIXTURE, "val", DataConfig(image_crop="top", crop_top=46), image_size=(480, 224))
    f = 800 / math.tan(math.radians(35))
    np.testing.assert_allclose(
        dataset[0].intrinsics[0].numpy(), [[0.3 * f, 0, 240], [0, 0.3 * f, 135 - 46], [0, 0, 1]], rtol=1e-5
    )
    none = AirCoDataset(FIXTURE, "val", DataConfig(image_crop="none"), image_size=(400, 300))
    np.testing.assert_allclose(none[0].intrinsics[0].numpy()[:2, 2], [200, 150], rtol=1e-6)
    assert none[0].images.shape[-2:] == (300, 400)
    with pytest.raises(UsageError, match="crop_top=50 leaves fewer than 224 rows"):
        AirCoDataset(FIXTURE, "val", DataConfig(image_crop="top", crop_top=50), image_size=(480, 224))


def test_the_dhd_grid_is_the_rig_frame_with_rows_along_x(val: AirCoDataset) -> None:
    from rsdfm.train.dhd_protocol import DHD_GRID, dhd_layout

    t = raw_tables()
    i = 2
    lidar = next(
        r
        for r in t["sample_data"].values()
        if r["sample_token"] == val.scenes[0].sample_tokens[i]
        and r["is_key_frame"]
        and r["filename"].endswith(".pcd.bin")
    )
    rig = transform(t["ego_pose"][lidar["ego_pose_token"]])
    truth = val.rig_targets(i, DHD_GRID)
    maps = dhd_layout(torch.from_numpy(truth["instance"][0])).numpy()  # [X, Y]
    assert maps.shape == (200, 200) and truth["valid"].all()
    np.testing.assert_allclose(truth["pose"][:2], rig[:2, 3])
    vehicles = [
        a
        for a in t["sample_annotation"].values()
        if a["sample_token"] == val.scenes[0].sample_tokens[i] and a["size"][1] > 3.5
    ]
    checked = 0
    for a in vehicles:
        x, y = (np.append(a["translation"], 1.0) @ np.linalg.inv(rig).T)[:2]
        if max(abs(x), abs(y)) > 45 or abs(abs(x) - abs(y)) < 4:
            continue  # near the edge, or where the transpose would land on it too
        row, col = int((x + 50) / 0.5), int((y + 50) / 0.5)  # DHD: maps[x index, y index]
        if maps[row, col]:
            checked += 1
            assert maps[col, row] != maps[row, col]
    assert checked >= 3


def copy_fixture(tmp_path: Path) -> Path:
    """A copy of the fixture's tables and split with the images linked, to break in place."""
    root = tmp_path / "Air-Co-Pred"
    shutil.copytree(TRAINVAL / "v1.0-trainval", root / "trainval" / "v1.0-trainval")
    shutil.copy(TRAINVAL / "splits.py", root / "trainval" / "splits.py")
    for folder in ("samples", "sweeps"):
        for channel in (TRAINVAL / folder).iterdir():
            (root / "trainval" / folder / channel.name).mkdir(parents=True)
            for file in channel.iterdir():
                (root / "trainval" / folder / channel.name / file.name).symlink_to(file)
    return root


def test_a_missing_table_or_a_camera_without_calibration_is_named(tmp_path: Path) -> None:
    root = copy_fixture(tmp_path)
    tables_dir = root / "trainval" / "v1.0-trainval"
    ego_poses = (tables_dir / "ego_pose.json").read_text()
    (tables_dir / "ego_pose.json").unlink()
    with pytest.raises(InputError, match=r"ego_pose\.json: missing table 'ego_pose'"):
        AirCoDataset(root, "val")
    (tables_dir / "ego_pose.json").write_text(ego_poses)
    calibrations = json.loads((tables_dir / "calibrated_sensor.json").read_text())
    camera = next(c for c in calibrations if c["camera_intrinsic"])
    camera["camera_intrinsic"] = []
    (tables_dir / "calibrated_sensor.json").write_text(json.dumps(calibrations))
    with pytest.raises(
        InputError,
        match=rf"calibrated_sensor\.json: calibrated_sensor {camera['token']} of camera channel UAV_\d "
        "has no 3×3",
    ):
        AirCoDataset(root, "val")


def test_a_camera_in_another_scenes_chain_is_reported(tmp_path: Path) -> None:
    root = copy_fixture(tmp_path)
    path = root / "trainval" / "v1.0-trainval" / "sample_data.json"
    rows = json.loads(path.read_text())
    samples = json.loads((root / "trainval" / "v1.0-trainval" / "sample.json").read_text())
    scene_of = {s["token"]: s["scene_token"] for s in samples}
    # A UAV_2 keyframe of scene-0-2 put into a sample of scene-0-1.
    row = next(
        r
        for r in rows
        if r["prev"]
        and "UAV_2" in r["filename"]
        and r["is_key_frame"]
        and scene_of[r["sample_token"]] != scene_of[samples[0]["token"]]
    )
    row["sample_token"] = samples[0]["token"]
    path.write_text(json.dumps(rows))
    with pytest.raises(
        InputError,
        match=rf"sample_data\.json: sample_data {row['token']} \(UAV_2 of sample .*, scene scene-0-1\) "
        r"follows sample_data .* of scene scene-0-2",
    ):
        AirCoDataset(root, "all")


def test_a_missing_or_unreadable_image_names_the_file_and_its_row(tmp_path: Path) -> None:
    root = copy_fixture(tmp_path)
    rows = json.loads((root / "trainval" / "v1.0-trainval" / "sample_data.json").read_text())
    row = next(r for r in rows if r["is_key_frame"] and r["filename"].endswith(".jpg"))
    image = root / "trainval" / row["filename"]
    image.unlink()
    with pytest.raises(InputError, match=rf"{image.name}: missing image of sample_data {row['token']}"):
        AirCoDataset(root, "all")
    image.write_bytes(b"not a jpeg")
    with pytest.raises(
        InputError, match=rf"{image.name}: cannot read the image of sample_data {row['token']}"
    ):
        AirCoDataset(root, "all")
