"""Checkpoints: weights and plain data only, loaded without unpickling code; RNG state that restores draws."""

from __future__ import annotations

import hashlib
import pickle
import random
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import SHIPPED_CHECKPOINT
from rsdfm.config import SCHEMA_VERSION, load_config
from rsdfm.errors import InputError
from rsdfm.models import build_model
from rsdfm.models.checkpoint import (
    checkpoint_sha256,
    load_checkpoint,
    model_from_checkpoint,
    restore_rng_state,
    rng_state,
    save_checkpoint,
)


class _Payload:
    """Unpickling this runs ``Path.touch(marker)``: the kind of code a weights-only load must not run."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (Path.touch, (self.marker,))


def test_the_shipped_checkpoint_is_weights_and_plain_data() -> None:
    checkpoint = torch.load(SHIPPED_CHECKPOINT, map_location="cpu", weights_only=True)
    assert {"config", "model"} <= set(checkpoint)
    model, config, _ = model_from_checkpoint(SHIPPED_CHECKPOINT)
    assert config.name == "cpu"
    loaded = model.state_dict()
    assert list(loaded) == list(checkpoint["model"])  # the model's own names, in its order
    for name, tensor in checkpoint["model"].items():  # stored as fp16, rebuilt as f32 with the same values
        assert tensor.dtype in (torch.float16, torch.int64), name
        assert torch.equal(loaded[name], tensor.float() if tensor.is_floating_point() else tensor), name


def test_save_then_load_gives_back_the_config_weights_and_state(tmp_path: Path) -> None:
    config = load_config("tiny")
    torch.manual_seed(0)
    model = build_model(config)
    path = tmp_path / "run" / "last.pt"
    save_checkpoint(path, model, config, step=7, rng=[rng_state()])
    checkpoint, loaded = load_checkpoint(path)
    assert loaded == config and checkpoint["step"] == 7
    for name, tensor in model.state_dict().items():
        assert torch.equal(checkpoint["model"][name], tensor), name
    assert not list(path.parent.glob("*.tmp"))


def test_a_checkpoint_holding_pickled_code_is_refused_without_running_it(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    path = tmp_path / "evil.pt"
    config = load_config("tiny")
    torch.save({"config": config.to_dict(), "model": {}, "extra": _Payload(marker)}, path)
    with pytest.raises(InputError, match=r"holds a pickled object \(getattr\)") as caught:
        load_checkpoint(path)
    assert not marker.exists()
    assert "\n" not in str(caught.value)  # one line for the CLI, not torch's page of advice
    # The payload is live: a plain unpickle does run it.
    pickle.loads(pickle.dumps(_Payload(marker)))
    assert marker.exists()


@pytest.mark.parametrize(
    "content", [b"", b"ab", b"hello", b'{"splits": []}', bytes(range(256)) * 20], ids=len
)
def test_a_file_that_is_not_a_checkpoint_says_what_it_is_not(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "not-a-checkpoint.pt"
    path.write_bytes(content)
    with pytest.raises(InputError) as caught:
        load_checkpoint(path)
    assert (
        str(caught.value) == f"{path} is not a checkpoint: not a torch.save archive (a zip with a data.pkl)"
    )


def test_a_zip_or_torch_file_that_is_not_an_rsdfm_checkpoint_says_so(tmp_path: Path) -> None:
    path = tmp_path / "archive.pt"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("notes.txt", "a zip, not torch.save's")
    with pytest.raises(InputError, match=r"not a torch\.save archive"):
        load_checkpoint(path)
    torch.save({"weights": torch.zeros(1)}, path)
    with pytest.raises(
        InputError, match="is not an rsdfm checkpoint: a torch archive without config and model"
    ):
        load_checkpoint(path)
    with pytest.raises(InputError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_a_checkpoint_of_a_newer_schema_is_a_clear_input_error(tmp_path: Path) -> None:
    config = load_config("tiny").to_dict()
    path = tmp_path / "future.pt"
    torch.save({"config": {**config, "schema_version": SCHEMA_VERSION + 1}, "model": {}}, path)
    with pytest.raises(InputError) as caught:
        load_checkpoint(path)
    assert str(caught.value) == (
        f"checkpoint {path}: the saved config is of schema {SCHEMA_VERSION + 1}, newer than the schema "
        f"{SCHEMA_VERSION} this rsdfm reads: read it with a newer rsdfm"
    )


def test_rng_state_survives_a_weights_only_round_trip_and_restores_every_generator(tmp_path: Path) -> None:
    torch.manual_seed(1)
    np.random.seed(2)
    random.seed(3)
    np.random.normal()  # leaves a cached gaussian in numpy's state
    path = tmp_path / "rng.pt"
    torch.save({"rng": [rng_state()]}, path)
    state = torch.load(path, weights_only=True)["rng"][0]

    def draws() -> tuple[float, ...]:
        return (torch.rand(1).item(), np.random.normal(), np.random.rand(), random.random())

    expected = draws()
    draws()
    restore_rng_state(state)
    assert draws() == expected


def test_checkpoint_sha256_is_the_files_digest(tmp_path: Path) -> None:
    path = tmp_path / "bytes.pt"
    path.write_bytes(b"abc" * 500_000)  # more than one read block
    assert checkpoint_sha256(path) == hashlib.sha256(b"abc" * 500_000).hexdigest()
