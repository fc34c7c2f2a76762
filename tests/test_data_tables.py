"""The committed fixture: tables resolve, tracks are continuous, velocities match positions, and broken
datasets fail with the file and token named."""

from __future__ import annotations

import itertools
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import TINY_DATA
from rsdfm.data import AirCoDataset
from rsdfm.data.tables import NuScenesTables
from rsdfm.errors import InputError


@pytest.fixture(scope="module")
def tables() -> NuScenesTables:
    return NuScenesTables(TINY_DATA)


@pytest.fixture
def broken(tmp_path: Path) -> Path:
    """A copy of the fixture's tables with the images linked, to break in place."""
    root = tmp_path / "airco"
    shutil.copytree(TINY_DATA / "v1.0-trainval", root / "v1.0-trainval")
    shutil.copy(TINY_DATA / "splits.json", root / "splits.json")
    (root / "samples").mkdir()
    for camera in (TINY_DATA / "samples").iterdir():
        (root / "samples" / camera.name).mkdir()
        for image in camera.iterdir():
            (root / "samples" / camera.name / image.name).symlink_to(image)
    return root


def test_fixture_loads_and_splits_partition_the_scenes(tables: NuScenesTables) -> None:
    train, val = AirCoDataset(TINY_DATA, "train"), AirCoDataset(TINY_DATA, "val")
    assert len(train) + len(val) == len(tables.tables["sample"])
    assert {s.name for s in train.scenes}.isdisjoint({s.name for s in val.scenes})


def test_tracks_are_continuous_over_consecutive_keyframes(tables: NuScenesTables) -> None:
    for instance in tables.tables["instance"]:
        chain, tok = [], instance["first_annotation_token"]
        while tok:
            row = tables.get("sample_annotation", tok)
            chain.append(row)
            tok = row["next"]
        assert len(chain) == instance["nbr_annotations"]
        assert chain[-1]["token"] == instance["last_annotation_token"]
        for a, b in itertools.pairwise(chain):
            # The next annotation of a track is in the next sample: no gaps, no jumps between scenes.
            assert tables.get("sample", a["sample_token"])["next"] == b["sample_token"]
            assert a["instance_token"] == b["instance_token"]


def test_velocities_agree_with_positions_over_keyframes(tables: NuScenesTables) -> None:
    errors = []
    for row in tables.tables["sample_annotation"]:
        if not row["prev"] or not row["next"]:
            continue
        prev, nxt = tables.get("sample_annotation", row["prev"]), tables.get("sample_annotation", row["next"])
        dt = (
            tables.get("sample", nxt["sample_token"])["timestamp"]
            - tables.get("sample", prev["sample_token"])["timestamp"]
        ) * 1e-6
        finite_difference = (np.array(nxt["translation"][:2]) - np.array(prev["translation"][:2])) / dt
        errors.append(np.linalg.norm(finite_difference - np.array(row["velocity"])))
    errors = np.array(errors)
    assert len(errors) > 500
    assert np.median(errors) < 0.1 and np.quantile(errors, 0.95) < 1.0


def test_missing_table_names_the_file(broken: Path) -> None:
    (broken / "v1.0-trainval" / "instance.json").unlink()
    with pytest.raises(InputError, match=r"instance\.json.*missing table"):
        AirCoDataset(broken, "train")


def test_dangling_token_names_the_file_and_the_token(broken: Path) -> None:
    path = broken / "v1.0-trainval" / "sample_annotation.json"
    rows = json.loads(path.read_text())
    rows[7]["instance_token"] = "deadbeef" * 4
    path.write_text(json.dumps(rows))
    with pytest.raises(InputError, match=rf"sample_annotation\.json.*{rows[7]['token']}.*{'deadbeef' * 4}"):
        AirCoDataset(broken, "train")


def test_missing_image_names_the_file_and_the_sample_data_token(broken: Path, tables: NuScenesTables) -> None:
    row = tables.tables["sample_data"][3]
    (broken / row["filename"]).unlink()
    with pytest.raises(InputError, match=rf"{re.escape(Path(row['filename']).name)}.*{row['token']}"):
        AirCoDataset(broken, "all")


def test_missing_split_file_is_an_input_error(broken: Path) -> None:
    (broken / "splits.json").unlink()
    with pytest.raises(InputError, match=r"splits\.json"):
        AirCoDataset(broken, "train")
    assert len(AirCoDataset(broken, "all")) > 0


def test_cli_reports_bad_dataset_in_one_line(broken: Path, run_rsdfm) -> None:
    (broken / "v1.0-trainval" / "sample.json").write_text("{not json")
    result = run_rsdfm("dataset-stats", broken, "--out", broken / "figs")
    assert result.returncode == 3
    lines = result.stderr.decode().strip().splitlines()
    assert len(lines) == 1 and "sample.json" in lines[0]


def test_statistics_read_per_view_visibility_by_camera_channel(broken: Path) -> None:
    """``view_visibility[k]`` belongs to channel k even where a sample lacks earlier views."""
    from rsdfm.data.stats import dataset_statistics

    full = dataset_statistics(broken)
    path = broken / "v1.0-trainval" / "sample_data.json"
    rows = json.loads(path.read_text())
    tables = NuScenesTables(broken)
    uav_1 = {
        c["token"]
        for c in tables.tables["calibrated_sensor"]
        if tables.get("sensor", c["sensor_token"])["channel"] == "UAV_1"
    }
    path.write_text(json.dumps([row for row in rows if row["calibrated_sensor_token"] not in uav_1]))
    without_uav_1 = dataset_statistics(broken)
    assert without_uav_1["images"] == full["images"] * 4 // 5
    per_view = "proportion_of_objects_per_observation"
    assert without_uav_1[per_view]["UAV_1"]["mean"] is None
    for channel in ("UAV_2", "UAV_3", "UAV_4", "UAV_5"):
        assert without_uav_1[per_view][channel] == full[per_view][channel], channel
