"""The commands on Air-Co-Pred's layout (``fixtures/aircopred-tiny``), pointed at its download root and at
its trainval/: dataset-stats, import-splits, the split and timestamp lines, bad input; and (slow) a few
training steps with DHD's data settings, eval in both protocols, demo and swarm with its four UAVs."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rsdfm.data import AirCoDataset, DataConfig
from rsdfm.data.splits import read_split_file
from rsdfm.errors import InputError

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "aircopred-tiny"
TRAINVAL = FIXTURE / "trainval"


def copy_tables(tmp_path: Path) -> Path:
    """The fixture's download root with copied tables and linked images."""
    root = tmp_path / "Air-Co-Pred"
    shutil.copytree(TRAINVAL / "v1.0-trainval", root / "trainval" / "v1.0-trainval")
    for folder in ("samples", "sweeps", "maps"):
        (root / "trainval" / folder).symlink_to(TRAINVAL / folder)
    return root


@pytest.mark.parametrize("data", [FIXTURE, TRAINVAL], ids=["root", "trainval"])
def test_dataset_stats_read_the_tables_from_the_root_or_trainval(
    run_rsdfm, tmp_path: Path, data: Path
) -> None:
    result = run_rsdfm("dataset-stats", data, "--out", tmp_path)
    assert result.returncode == 0, result.stderr.decode()
    stats = json.loads((tmp_path / "dataset_stats.json").read_text())
    assert stats["tables"] == str(TRAINVAL / "v1.0-trainval")
    assert (
        stats["images"] == 4 * stats["samples"] == 4 * 14 and len(stats["objects_seen_by_n_uavs"]["n"]) == 5
    )
    assert str(TRAINVAL / "v1.0-trainval") in result.stdout.decode()


def test_a_missing_split_is_one_line_naming_the_three_ways_out(run_rsdfm, tmp_path: Path) -> None:
    root = copy_tables(tmp_path)
    result = run_rsdfm("train", "--config", "tiny", "--data", root, "--out", tmp_path / "run")
    lines = result.stderr.decode().strip().splitlines()
    assert result.returncode == 3 and len(lines) == 1, lines
    for way_out in ("--split-file", "splits.py into", "rsdfm import-splits"):
        assert way_out in lines[0]
    assert not (tmp_path / "run").exists()


def test_dhds_splits_py_is_read_as_data_and_never_run(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    splits = tmp_path / "splits.py"
    splits.write_text(
        "from nuscenes import NuScenes\n"
        f"open({str(marker)!r}, 'w').write('ran')\n"
        "train_detect = ['scene-0-1']\n"
        "train_track = ['scene-0-1', 'scene-0-1']\n"
        "train = list(sorted(set(train_detect + train_track)))\n"
        "val = ['scene-0-2']\n"
        "test = val\n"
        "def create_splits_scenes():\n"
        "    raise SystemExit(9)\n"
    )
    assert read_split_file(splits) == {
        "train_detect": ["scene-0-1"],
        "train_track": ["scene-0-1", "scene-0-1"],
        "train": ["scene-0-1"],
        "val": ["scene-0-2"],
        "test": ["scene-0-2"],
    }
    assert not marker.exists()
    root = copy_tables(tmp_path)
    dataset = AirCoDataset(root, "test", DataConfig(split_file=str(splits)))
    assert dataset.split_file == splits and [s.name for s in dataset.scenes] == ["scene-0-2"]


def test_import_splits_writes_splits_json_beside_the_tables(run_rsdfm, tmp_path: Path) -> None:
    root = copy_tables(tmp_path)
    result = run_rsdfm("import-splits", TRAINVAL / "splits.py", "--data", root)
    assert result.returncode == 0, result.stderr.decode()
    written = json.loads((root / "trainval" / "splits.json").read_text())
    assert written["train"] == ["scene-0-1"] and written["test"] == written["val"] == ["scene-0-2"]
    assert AirCoDataset(root, "val").split_file == root / "trainval" / "splits.json"
    # A split naming a scene the dataset lacks is refused, and nothing is written.
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"val": ["scene-0-99"]}))
    other = copy_tables(tmp_path / "other")
    result = run_rsdfm("import-splits", bad, "--data", other)
    assert result.returncode == 3 and b"scene-0-99" in result.stderr
    assert not (other / "trainval" / "splits.json").exists()


def test_the_timestamp_unit_is_inferred_set_or_refused(tmp_path: Path) -> None:
    assert AirCoDataset(FIXTURE, "val").keyframe_interval_s == pytest.approx(0.5)
    as_us = AirCoDataset(FIXTURE, "val", DataConfig(timestamp_unit="us"))
    assert as_us.keyframe_interval_s == pytest.approx(5.0)
    root = copy_tables(tmp_path)
    path = root / "trainval" / "v1.0-trainval" / "sample.json"
    samples = json.loads(path.read_text())
    for sample in samples:
        sample["timestamp"] *= 1000  # 5·10⁹ per keyframe: no unit makes that 0.05–2 s
    path.write_text(json.dumps(samples))
    with pytest.raises(InputError, match=r"5000000000 timestamp units apart.*set data\.timestamp_unit"):
        AirCoDataset(root, "all")


def test_bad_data_is_one_line_exit_3_and_nothing_written(run_rsdfm, tmp_path: Path) -> None:
    root = copy_tables(tmp_path)
    shutil.copy(TRAINVAL / "splits.py", root / "trainval" / "splits.py")
    (root / "trainval" / "v1.0-trainval" / "calibrated_sensor.json").unlink()
    result = run_rsdfm("train", "--config", "tiny", "--data", root, "--out", tmp_path / "run")
    lines = result.stderr.decode().strip().splitlines()
    assert result.returncode == 3 and len(lines) == 1 and "calibrated_sensor.json" in lines[0]
    assert not (tmp_path / "run").exists()


def test_dhds_protocol_refuses_a_dataset_without_a_shared_rig(run_rsdfm) -> None:
    ours = Path(__file__).resolve().parents[1] / "fixtures" / "airco-tiny"  # one ego pose per drone
    checkpoint = ours.parent / "checkpoints" / "rsdfm-cpu.pt"
    result = run_rsdfm("eval", "--checkpoint", checkpoint, "--data", ours, "--protocol", "dhd", "--no-timing")
    lines = result.stderr.decode().strip().splitlines()
    assert result.returncode == 2 and "share no rig" in lines[-1], lines


# --- the whole pipeline (slow) ---------------------------------------------------------------------

DHD_SETTINGS = """base: tiny-tasks
data:
  visibility: dhd
  refine_tracks: true
  category_map: {"*vehicle*": vehicle, "human.pedestrian*": pedestrian}
  image_crop: top
train: {max_steps: 2, val_max_batches: 1, checkpoint_every_steps: 0}
"""


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny model with DHD's data settings, trained two steps on the fixture's download root."""
    from rsdfm.cli import main

    out = tmp_path_factory.mktemp("aircopred-run")
    (out / "dhd-tiny.yaml").write_text(DHD_SETTINGS)
    args = ["train", "--config", out / "dhd-tiny.yaml", "--data", FIXTURE, "--out", out / "run"]
    assert main([str(arg) for arg in args]) == 0
    return out / "run" / "checkpoints" / "last.pt"


@pytest.mark.parametrize(
    "data", [pytest.param(FIXTURE, id="root"), pytest.param(TRAINVAL, id="trainval", marks=pytest.mark.slow)]
)
def test_eval_in_both_protocols(run_rsdfm, trained: Path, tmp_path: Path, data: Path) -> None:
    common = ("eval", "--checkpoint", trained, "--data", data, "--no-timing", "--max-samples", "1")
    ours = run_rsdfm(*common, "--json", tmp_path / "ours.json")
    assert ours.returncode == 0, ours.stderr.decode()
    document = json.loads((tmp_path / "ours.json").read_text())
    assert set(document["methods"]["rsdfm"]) == {"long", "short"} and document["num_ego_frames"] == 4
    assert "keyframes every 0.5 s" in ours.stderr.decode()
    dhd = run_rsdfm(*common, "--protocol", "dhd", "--json", tmp_path / "dhd.json")
    assert dhd.returncode == 0, dhd.stderr.decode()
    result = json.loads((tmp_path / "dhd.json").read_text())
    assert result["protocol"] == "dhd" and result["windows"] == 1
    assert result["grid"] == {
        "frame": "rig",
        "rows": "x",
        "columns": "y",
        "x": [-50.0, 50.0],
        "y": [-50.0, 50.0],
        "resolution": 0.5,
        "shape": [200, 200],
    }
    for mode in ("no_collab", "rsdfm"):
        scores = result["methods"][mode]["dhd"]
        for task, keys in (("seg", ("IoU", "PQ", "SQ", "RQ")), ("pred", ("IoU", "VPQ"))):
            assert all(0.0 <= scores[task][key] <= 1.0 for key in keys)
    assert "DHD protocol: 1 complete windows" in dhd.stdout.decode()


def test_eval_takes_the_split_file_on_the_command_line(run_rsdfm, trained: Path, tmp_path: Path) -> None:
    root = copy_tables(tmp_path)  # no split beside its tables
    common = ("eval", "--checkpoint", trained, "--data", root, "--no-timing", "--max-samples", "1", "--quiet")
    assert run_rsdfm(*common).returncode == 3
    result = run_rsdfm(*common, "--split-file", TRAINVAL / "splits.py", "--json", tmp_path / "eval.json")
    assert result.returncode == 0, result.stderr.decode()
    assert json.loads((tmp_path / "eval.json").read_text())["config"]["data"]["split_file"] == str(
        TRAINVAL / "splits.py"
    )


@pytest.mark.slow
def test_train_reads_trainval_too(run_rsdfm, tmp_path: Path) -> None:
    (tmp_path / "dhd-tiny.yaml").write_text(DHD_SETTINGS.replace("max_steps: 2", "max_steps: 1"))
    result = run_rsdfm(
        "train", "--config", tmp_path / "dhd-tiny.yaml", "--data", TRAINVAL, "--out", tmp_path / "run"
    )
    assert result.returncode == 0, result.stderr.decode()
    assert (tmp_path / "run" / "checkpoints" / "last.pt").is_file()
    assert f"read {TRAINVAL / 'v1.0-trainval'}: 1 scenes (split 'train'" in result.stderr.decode()


@pytest.mark.slow
def test_demo_plays_the_four_uavs(run_rsdfm, trained: Path, tmp_path: Path) -> None:
    result = run_rsdfm(
        "demo",
        "--out",
        tmp_path / "demo",
        "--frames",
        "2",
        "--no-figures",
        "--quiet",
        "--set",
        f"session.data={TRAINVAL}",
        "--set",
        f"session.checkpoint={trained}",
    )
    assert result.returncode == 0, result.stderr.decode()
    metrics = json.loads((tmp_path / "demo" / "metrics.json").read_text())
    assert sorted(metrics["uavs"]) == ["1", "2", "3", "4"]
    detections = json.loads((tmp_path / "demo" / "detections.json").read_text())
    stamps = [frame["stamp_ns"] for frame in detections["frames"]]
    assert stamps == sorted(stamps) and stamps[1] - stamps[0] == 500_000_000  # 0.5 s of 100-ns ticks


@pytest.mark.slow
def test_swarm_flies_the_four_uavs(trained: Path, tmp_path: Path) -> None:
    session = tmp_path / "session.yaml"
    session.write_text(f"session: {{data: {FIXTURE}, checkpoint: {trained}, frames: 2}}\n")
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "rsdfm.cli",
            "swarm",
            "--out",
            str(tmp_path / "swarm"),
            "--config",
            str(session),
            "--uavs",
            "4",
            "--quiet",
        ],
        capture_output=True,
        timeout=600,
        check=False,
    )
    assert result.returncode == 0, result.stderr.decode()
    report = json.loads((tmp_path / "swarm" / "report.json").read_text())
    assert sorted(report["uavs"]) == ["1", "2", "3", "4"]
    assert len(json.loads((tmp_path / "swarm" / "detections.json").read_text())["frames"]) == 2
