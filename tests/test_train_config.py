"""Run configs: every shipped YAML loads, inherits, round-trips through a checkpoint dict, rejects typos."""

from __future__ import annotations

from pathlib import Path

import pytest

from rsdfm.config import CONFIG_DIR, config_from_dict, load_config
from rsdfm.errors import UsageError

SHIPPED = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_config_loads_and_round_trips(name: str) -> None:
    config = load_config(name)
    assert config.name == name
    assert config_from_dict(config.to_dict()) == config


def test_paper_config_is_the_papers_setting() -> None:
    model = load_config("paper").model
    assert (model.encoder.image_height, model.encoder.image_width) == (256, 704)
    assert (model.encoder.embed_dim, model.encoder.depths) == (96, (2, 2, 6, 2))
    assert (model.bev.half_extent, model.bev.resolution, model.bev.z_max) == (75.0, 0.75, 10.0)
    assert (model.gbg.depth_bins, model.gbg.num_bins) == ("relative", 100)
    assert (model.hlfdc.window, model.channels) == (4, 64)
    assert load_config("paper").train.lr == 2e-4


def test_a_config_inherits_from_its_base_and_overrides_only_what_it_names() -> None:
    cpu, no_hlfdc, lss = load_config("cpu"), load_config("cpu-no-hlfdc"), load_config("cpu-lss-no-hlfdc")
    assert cpu.model.hlfdc.window == 4  # from paper
    assert cpu.model.channels == 32
    assert not no_hlfdc.model.hlfdc.enabled and no_hlfdc.model.encoder == cpu.model.encoder
    assert lss.model.gbg.depth_bins == "absolute" and not lss.model.hlfdc.enabled


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("base: cpu\nmodel: {chanels: 8}\n", "model.chanels"),
        ("base: cpu\nmodel: {gbg: {depth_bins: metric}}\n", "depth_bins"),
        ("base: cpu\nmodel: {hlfdc: {window: 3}}\n", "window=3"),
        ("base: cpu\ntrain: {epochs: many}\n", "train.epochs"),
        ("base: cpu\ntrain: {wire_quant: int4}\n", "wire_quant"),
        ("base: nowhere\n", "no config"),
        ("[1, 2]\n", "mapping"),
    ],
)
def test_bad_configs_are_one_line_usage_errors(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(UsageError, match=message):
        load_config(str(path))


def test_unknown_config_name_lists_the_shipped_ones() -> None:
    with pytest.raises(UsageError, match="cpu"):
        load_config("no-such-config")
