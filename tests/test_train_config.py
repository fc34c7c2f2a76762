"""Run configs: every shipped YAML loads, inherits, round-trips through a checkpoint dict, takes overrides,
rejects typos and bad values with one line naming the key; the collaboration section is its method's; a
saved config of another schema is refused, and the shipped checkpoint still scores what it scored."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from conftest import SHIPPED_CHECKPOINT, TINY_DATA
from rsdfm.baselines import V2VNetConfig, register_baselines
from rsdfm.config import (
    CONFIG_DIR,
    METHODS,
    SCHEMA_VERSION,
    HlfdcConfig,
    RsdfmConfig,
    RunConfig,
    config_from_dict,
    load_config,
)
from rsdfm.errors import UsageError

SHIPPED = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


@pytest.fixture(autouse=True)
def _baselines() -> None:
    register_baselines()  # the shipped configs name them


def write(directory: Path, text: str, name: str = "run") -> str:
    path = directory / f"{name}.yaml"
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_config_loads_and_round_trips(name: str) -> None:
    config = load_config(name)
    assert config.name == name
    assert config_from_dict(config.to_dict()) == config
    # The saved form is plain data: it survives YAML (the run directory's config.yaml) unchanged.
    assert config_from_dict(yaml.safe_load(yaml.safe_dump(config.to_dict()))) == config


def test_paper_config_is_the_papers_setting() -> None:
    config = load_config("paper")
    model = config.model
    assert (model.encoder.image_height, model.encoder.image_width) == (256, 704)
    assert (model.encoder.embed_dim, model.encoder.depths) == (96, (2, 2, 6, 2))
    assert (config.grid.half_extent, config.grid.resolution, config.grid.z_max) == (75.0, 0.75, 10.0)
    assert config.grid.long_grid.shape == (200, 200) and config.grid.short_grid.shape == (100, 100)
    assert (model.gbg.depth_bins, model.gbg.num_bins) == ("relative", 100)
    assert model.collaboration == RsdfmConfig(hlfdc={"enabled": True, "window": 4, "num_heads": 4})
    assert (model.channels, model.tasks) == (64, ("det", "seg", "pred"))
    # PowerBEV's horizons: 2 past keyframes + the present (1 s at 2 Hz), 4 future ones (2 s); vehicles.
    assert (config.data.past_frames, config.data.future_frames) == (2, 4)
    assert config.data.segmentation_classes == ("vehicle",)
    assert config.train.lr == 2e-4


def test_cpu_config_is_the_multi_task_model_on_two_threads() -> None:
    config = load_config("cpu")
    assert config.model.tasks == ("det", "seg", "pred")
    assert (config.data.past_frames, config.data.future_frames) == (2, 4)
    assert (config.train.num_threads, config.train.time_budget_minutes) == (2, 100)
    assert (config.model.seg.hidden, config.model.pred.hidden) == (32, 16)
    assert load_config("tiny").model.tasks == ("det",)
    tasks = load_config("tiny-tasks")
    assert (
        tasks.model.tasks == ("det", "seg", "pred")
        and tasks.model.encoder == load_config("tiny").model.encoder
    )


def hlfdc(config: RunConfig) -> HlfdcConfig:
    settings = config.model.collaboration
    assert isinstance(settings, RsdfmConfig)
    return settings.hlfdc


def test_a_config_inherits_from_its_base_and_overrides_only_what_it_names() -> None:
    cpu, no_hlfdc, lss = load_config("cpu"), load_config("cpu-no-hlfdc"), load_config("cpu-lss-no-hlfdc")
    assert hlfdc(cpu).window == 4  # from paper
    assert cpu.model.channels == 32 and cpu.grid.resolution == 1.5 and cpu.grid.half_extent == 75.0
    assert not hlfdc(no_hlfdc).enabled and no_hlfdc.model.encoder == cpu.model.encoder
    assert hlfdc(no_hlfdc).window == 4  # merged into the base's section, not replacing it
    assert lss.model.gbg.depth_bins == "absolute" and not hlfdc(lss).enabled


def test_a_base_beside_the_file_wins_over_a_shipped_one(tmp_path: Path) -> None:
    write(tmp_path, "base: tiny\nmodel: {channels: 24}\n", name="cpu")  # shadows the shipped `cpu`
    config = load_config(write(tmp_path, "base: cpu\ntrain: {epochs: 3}\n"))
    assert (config.model.channels, config.train.epochs, config.grid.resolution) == (24, 3, 5.0)
    assert config.name == "run"


def test_a_config_that_inherits_from_itself_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="inherits from itself"):
        load_config(write(tmp_path, "base: loop\n", name="loop"))


def test_overrides_set_nested_keys_lists_and_sections() -> None:
    config = load_config(
        "cpu",
        overrides=(
            "train.lr=1e-3",
            "model.collaboration.hlfdc.window=5",
            "model.encoder.depths=[1, 1, 2]",
            "model.tasks=[det, seg]",
            "data={past_frames: 1}",
            "data.cameras=[UAV_1, UAV_2]",
            "model.collaboration.hlfdc.enabled=false",
            "name=other",
        ),
    )
    assert config.train.lr == 1e-3 and isinstance(config.train.lr, float)
    assert hlfdc(config).window == 5 and not hlfdc(config).enabled
    assert config.model.encoder.depths == (1, 1, 2) and config.model.encoder.num_heads == (2, 4, 8)
    assert config.model.tasks == ("det", "seg")
    # A mapping value merges into the section, like a file over its base.
    assert (config.data.past_frames, config.data.future_frames) == (1, 4)
    assert config.data.cameras == ("UAV_1", "UAV_2") and config.name == "other"
    # Later overrides win; untouched sections keep the file's values.
    assert load_config("cpu", ("train.epochs=2", "train.epochs=7")).train.epochs == 7
    assert config.model.gbg == load_config("cpu").model.gbg


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("model.collaboration.hlfdc.windw=8", "unknown config key model.collaboration.hlfdc.windw"),
        ("model.hlfdc.window=8", "unknown config key model.hlfdc"),  # the layout of schema 2
        ("data.past_frame=1", "unknown config key data.past_frame"),
        ("grid.x=1", "unknown config key grid.x"),
        ("seeds=1", "unknown config key seeds"),
        ("train.lr=fast", "config key train.lr: .*'fast'"),
        ("model.channels.x=1", "config key model.channels: .*valid integer"),
        ("model.encoder.depths=[2, two]", r"config key model\.encoder\.depths\[1\]"),
        ("model.tasks=[det, track]", r"config key model\.tasks\[1\]: .*'det', 'seg' or 'pred'"),
        ("model.collaboration.hlfdc.enabled=maybe", "config key model.collaboration.hlfdc.enabled"),
        ("train.epochs", "must be KEY=VALUE"),
        ("=3", "must be KEY=VALUE"),
        ("train..lr=1", "must be KEY=VALUE"),
        ("train.lr=[1", "not valid YAML"),
    ],
)
def test_bad_overrides_are_one_line_usage_errors(override: str, message: str) -> None:
    with pytest.raises(UsageError, match=message) as caught:
        load_config("tiny", overrides=(override,))
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("base: cpu\nmodel: {chanels: 8}\n", "unknown config key model.chanels"),
        ("base: cpu\nmodel: {bev: {resolution: 2.0}}\n", "unknown config key model.bev"),
        ("base: cpu\nmodel: {encoder: {depth: [1]}}\n", "unknown config key model.encoder.depth"),
        ("base: cpu\nmodel: {head: {score: 0.2}}\n", "unknown config key model.head.score"),
        ("base: cpu\ndata: {past_frame: 1}\n", "unknown config key data.past_frame"),
        ("base: cpu\ndata: {image_size: [10, 10]}\n", "unknown config key data.image_size"),
        ("base: cpu\ngrid: {size: 3}\n", "unknown config key grid.size"),
        ("base: cpu\ntrain: {lr: 0.1, epoch: 3}\n", "unknown config key train.epoch"),
        ("base: cpu\nextra: 1\n", "unknown config key extra"),
        ("base: cpu\nmodel: {gbg: {depth_bins: metric}}\n", "model.gbg.depth_bins: .*'metric'"),
        (
            "base: cpu\nmodel: {collaboration: {hlfdc: {window: 101}}}\n",
            "^config: model.collaboration.hlfdc.window=101 is larger than the BEV",
        ),
        (
            "base: cpu\nmodel: {collaboration: {hlfdc: {window: 0}}}\n",
            "model.collaboration.hlfdc.window: .*greater than or equal to 1",
        ),
        ("base: cpu\nmodel: {channels: 31}\n", "model.channels: must be even"),
        (
            "base: cpu\nmodel: {collaboration: {hlfdc: {num_heads: 3}}}\n",
            "model.collaboration.hlfdc.num_heads=3 must divide channels / 2 = 16",
        ),
        ("base: cpu\nmodel: {tasks: [seg]}\n", "model.tasks: must include det"),
        ("base: cpu\nmodel: {tasks: [det, det]}\n", "model.tasks: names a task twice"),
        ("base: cpu\nmodel: {tasks: [det, seg, pred]}\ndata: {future_frames: 0}\n", "pred.*future_frames"),
        ("base: cpu\nmodel: {tasks: [det, pred]}\n", "model.tasks: has pred, which needs seg"),
        ("base: cpu\nmodel: {seg: {class_weights: [1.0]}}\n", "model.seg.class_weights needs 2 values"),
        ("base: cpu\nmodel: {pred: {class_weights: [1.0]}}\n", "model.pred.class_weights"),
        ("base: cpu\nmodel: {seg: {nms_kernel: 4}}\n", "model.seg.nms_kernel: must be odd"),
        ("base: cpu\nmodel: {seg: {top_k_ratio: 0}}\n", "model.seg.top_k_ratio"),
        ("base: cpu\nmodel: {pred: {flow_norm: l2}}\n", "model.pred.flow_norm"),
        ("base: cpu\nmodel: {pred: {hiden: 8}}\n", "unknown config key model.pred.hiden"),
        ("base: cpu\ntrain: {task_weights: {seg: -1}}\n", "train.task_weights.seg"),
        ("base: cpu\ntrain: {task_weights: {track: 1}}\n", "unknown config key train.task_weights.track"),
        ("base: cpu\nmodel: {gbg: {min_depth: 300.0}}\n", "model.gbg: max_depth must be above min_depth"),
        ("base: cpu\ngrid: {half_extent: 75.2}\n", "config key grid: half_extent=75.2 must be a multiple"),
        ("base: cpu\ngrid: {short_half_extent: 80.0}\n", "grid: short_half_extent must not exceed"),
        ("base: cpu\ngrid: {resolution: -1.0}\n", "grid.resolution: .*greater than 0"),
        ("base: cpu\ndata: {segmentation_classes: [car]}\n", "data.segmentation_classes: .*car"),
        ("base: cpu\ndata: {past_frames: -1}\n", "data.past_frames"),
        ("base: cpu\ndata: {cameras: UAV_1}\n", "data.cameras: .*tuple"),
        ("base: cpu\ntrain: {epochs: many}\n", "train.epochs: .*'many'"),
        ("base: cpu\ntrain: {wire_quant: int4}\n", "train.wire_quant: .*'int4'"),
        ("base: cpu\ntrain: 3\n", "config key train: "),
        ("base: cpu\nmodel: {tasks: det}\n", "model.tasks"),
        ("base: nowhere\n", "no config 'nowhere'"),
        ("[1, 2]\n", "must be a mapping"),
        ("model: {channels: [1\n", "not valid YAML"),
    ],
)
def test_bad_configs_are_one_line_usage_errors(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(UsageError, match=message) as caught:
        load_config(write(tmp_path, text))
    assert "\n" not in str(caught.value)


def test_several_problems_are_counted_on_the_one_line(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match=r"^unknown config key train\.a \(and 1 more\)$"):
        load_config(write(tmp_path, "train: {a: 1, b: 2}\n"))


def test_unknown_config_name_lists_the_shipped_ones() -> None:
    with pytest.raises(UsageError, match="cpu"):
        load_config("no-such-config")


def test_configs_are_frozen_and_replace_validates() -> None:
    config = load_config("tiny")
    with pytest.raises(ValueError, match="frozen"):
        config.train.lr = 1.0  # type: ignore[misc]
    changed = config.replace(train=config.train.replace(batch_size=3))
    assert changed.train.batch_size == 3 and config.train.batch_size == 1
    assert changed.model == config.model
    with pytest.raises(UsageError, match="config key batch_size"):
        config.train.replace(batch_size=0)


@pytest.mark.parametrize(("version", "message"), [(2, "older"), (None, "schema 1, older"), (4, "newer")])
def test_a_saved_config_of_another_schema_is_refused_saying_which(version: int | None, message: str) -> None:
    saved = load_config("tiny").to_dict()
    if version is None:
        del saved["schema_version"]  # schema 1 had no version
    else:
        saved["schema_version"] = version
    with pytest.raises(UsageError, match=f"{message} than the schema {SCHEMA_VERSION} this rsdfm reads"):
        config_from_dict(saved)


def test_a_method_names_its_section_and_switching_method_drops_the_others_settings() -> None:
    tiny = load_config("tiny")  # RS-DFM's own, its HLFDC at window 3
    v2vnet = load_config("tiny", ("model.collaboration.method=v2vnet",))
    assert v2vnet.model.collaboration == V2VNetConfig(rounds=2)
    saved = v2vnet.to_dict()["model"]
    assert saved["collaboration"] == {"method": "v2vnet", "rounds": 2}  # no other method's section
    assert not set(saved) & set(METHODS) and "hlfdc" not in saved
    assert config_from_dict(v2vnet.to_dict()) == v2vnet
    three = load_config("tiny", ("model.collaboration={method: v2vnet, rounds: 3}",))
    assert three.model.collaboration == V2VNetConfig(rounds=3)
    # A section naming the same method merges into the base's: the window of tiny stays.
    col = load_config("tiny", ("model.collaboration={method: rsdfm, hlfdc: {ego_candidate: col}}",))
    assert (hlfdc(col).window, hlfdc(col).ego_candidate) == (hlfdc(tiny).window, "col")
    assert hlfdc(tiny).window == 3


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ("model.collaboration.method=v2vnet", "model.collaboration.roundz=3"),
            "^config key model.collaboration: roundz is not a setting of method v2vnet "
            r"\(its settings: rounds\)$",
        ),
        (  # another method's settings under this one
            ("model.collaboration.method=v2vnet", "model.collaboration.hlfdc.window=3"),
            "hlfdc is not a setting of method v2vnet",
        ),
        (
            ("model.collaboration.method=early", "model.collaboration.rounds=2"),
            r"rounds is not a setting of method early \(its settings: none\)",
        ),
        (
            ("model.collaboration.method=v2vnet", "model.collaboration.rounds=0"),
            "model.collaboration.rounds: ",
        ),
        (("model.v2vnet.rounds=2",), "unknown config key model.v2vnet"),
        (("model.collaboration.method=v2vnt",), "no collaboration method 'v2vnt' .*v2vnet"),
        (("model.collaboration=v2vnet",), "model.collaboration: must be a mapping that names its method"),
        (
            ("model.collaboration.method=v2xvit", "model.collaboration.num_heads=3"),
            "model.collaboration.num_heads=3 must divide channels = 16",
        ),
        (
            ("model.collaboration.method=where2comm", "model.collaboration.kernel=4"),
            "model.collaboration.kernel: must be odd",
        ),
    ],
)
def test_a_bad_collaboration_section_is_one_line_naming_the_key(
    overrides: tuple[str, ...], message: str
) -> None:
    with pytest.raises(UsageError, match=message) as caught:
        load_config("tiny", overrides)
    assert "\n" not in str(caught.value)


def test_a_method_this_process_has_not_registered_says_how_to(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delitem(METHODS, "v2xvit")
    with pytest.raises(UsageError, match=r"'v2xvit'.*register_baselines"):
        load_config("cpu-v2xvit")
    assert load_config("cpu-v2vnet").model.collaboration == V2VNetConfig(rounds=2)


def test_the_shipped_checkpoint_still_scores_what_it_scored_on_the_tiny_val_split() -> None:
    """Pinned from the first 4 val frames of fixtures/airco-tiny when the three-task checkpoint was
    shipped (2026-12-16; the same call gives these numbers exactly; the tolerance only absorbs another
    torch thread count): a change of the model, the exchange or the metrics that moves them is seen."""
    from rsdfm.data import make_dataset
    from rsdfm.models.checkpoint import model_from_checkpoint
    from rsdfm.train.evaluation import evaluate
    from rsdfm.train.trainer import make_loader

    model, config, _ = model_from_checkpoint(SHIPPED_CHECKPOINT)
    loader = make_loader(make_dataset(config, TINY_DATA, "val"), config)
    result = evaluate(model.eval(), loader, config, progress=False, max_batches=4)
    expected = {
        ("no_collab", "long"): (0.0804064796358195, 0.09640015157256536, 0.06609480650266149),
        ("no_collab", "short"): (0.06594357440386528, 0.03788546255506608, 0.03959731543624161),
        ("rsdfm", "long"): (0.35252982079412803, 0.360889627168697, 0.19798583725565017),
        ("rsdfm", "short"): (0.413911642061673, 0.3863322428207925, 0.22233229058046572),
    }
    for (mode, scope), (mean_ap, pq, vpq) in expected.items():
        scores = result["methods"][mode][scope]
        measured = (scores["mAP"], scores["seg"]["PQ"], scores["pred"]["VPQ"])
        assert measured == pytest.approx((mean_ap, pq, vpq), abs=1e-3), (mode, scope)
    assert (result["num_ego_frames"], result["wire_bytes_per_message"]) == (20, 680181.0)
