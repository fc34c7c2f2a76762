"""Session configs: the shipped one loads, overrides and `base:` apply, typos and bad values are one line."""

from __future__ import annotations

from pathlib import Path

import pytest

from rsdfm.errors import UsageError
from rsdfm.session.config import load_session_config, session_config_from_dict
from rsdfm.session.link import LinkConfig


def write(directory: Path, text: str, name: str = "session") -> str:
    path = directory / f"{name}.yaml"
    path.write_text(text)
    return str(path)


def test_the_shipped_demo_config_and_its_round_trip() -> None:
    config = load_session_config("demo")
    assert (config.quant, config.zstd_level, config.frames) == ("int8", 1, 10)
    assert config.link == LinkConfig(
        bandwidth_bytes_per_s=4e6, latency_s=0.02, loss_probability=0.02, deadline_s=0.25, seed=0
    )
    assert session_config_from_dict(config.to_dict()) == config


def test_overrides_and_inheritance(tmp_path: Path) -> None:
    config = load_session_config(
        "demo", ("session.frames=3", "session.link.latency_s=0.5", "session.scene=s1")
    )
    assert (config.frames, config.link.latency_s, config.scene) == (3, 0.5, "s1")
    assert config.link.deadline_s == 0.25  # the rest of the section stays
    # A base is found beside the file; a bare mapping is read as the session section.
    write(tmp_path, "session: {quant: f16, link: {seed: 4}}\n", name="mine")
    child = load_session_config(write(tmp_path, "base: mine\nsession: {frames: 2}\n"))
    assert (child.quant, child.link.seed, child.frames, child.split) == ("f16", 4, 2, "val")
    bare = load_session_config(
        write(tmp_path, "frames: 4\nlink: {seed: 2}\n", name="bare"), ("session.split=x",)
    )
    assert (bare.frames, bare.link.seed, bare.split) == (4, 2, "x")


@pytest.mark.parametrize(
    ("text", "overrides", "message"),
    [
        ("session: {frame: 2}\n", (), "unknown config key session.frame"),
        ("session: {link: {latncy_s: 0.1}}\n", (), "unknown config key session.link.latncy_s"),
        ("session: {}\nextra: 1\n", (), "unknown config key extra"),
        ("session: {}\n", ("link.seed=1",), "unknown config key link"),
        ("session: {}\n", ("session.link.seeds=1",), "unknown config key session.link.seeds"),
        ("session: {frames: 0}\n", (), "config key session.frames: .*greater than or equal to 1"),
        ("session: {quant: int4}\n", (), "config key session.quant: .*'int4'"),
        ("session: {link: {loss_probability: 1.5}}\n", (), "session.link.loss_probability: .*1.5"),
        ("session: {link: {bandwidth_bytes_per_s: -1}}\n", (), "session.link.bandwidth_bytes_per_s"),
        ("session: {}\n", ("session.link.latency_s=soon",), "session.link.latency_s: .*'soon'"),
        ("session: {}\n", ("session.frames",), "must be KEY=VALUE"),
    ],
)
def test_bad_session_configs_are_one_line_usage_errors(
    tmp_path: Path, text: str, overrides: tuple[str, ...], message: str
) -> None:
    with pytest.raises(UsageError, match=message) as caught:
        load_session_config(write(tmp_path, text), overrides)
    assert "\n" not in str(caught.value)
