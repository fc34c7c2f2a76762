"""``train.device``: its resolution (auto, cpu, cuda[:N], torchrun's LOCAL_RANK), its one-line errors, the
batch's move to a device (every tensor, the identifiers kept), the crate's host round trip (a no-op on
the CPU) and the exchange's share of a step in `rsdfm bench step`.

No GPU here: CUDA's presence is mocked for the resolution, and the ``meta`` device stands in for a GPU
for the batch's move (a tensor that stayed behind is still on the CPU).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import TINY_DATA
from rsdfm.codec import torch_ops
from rsdfm.config import load_config
from rsdfm.data import collate, make_dataset
from rsdfm.errors import UsageError
from rsdfm.train.device import process_group_backend, resolve_device, with_device


def on(device: str):
    return with_device(load_config("tiny"), device)


@pytest.fixture
def two_gpus(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.delenv("LOCAL_RANK", raising=False)


@pytest.fixture
def no_gpu(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_auto_is_the_cpu_without_cuda_and_cpu_is_always_the_cpu(no_gpu: None) -> None:
    assert resolve_device(on("auto")) == torch.device("cpu")
    assert resolve_device(on("cpu")) == torch.device("cpu")


def test_auto_and_cuda_take_the_ranks_gpu_and_an_index_stays_as_named(
    two_gpus: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert resolve_device(on("auto")) == torch.device("cuda", 0)
    assert resolve_device(on("cpu")) == torch.device("cpu")
    monkeypatch.setenv("LOCAL_RANK", "1")  # torchrun's second process on this node
    assert resolve_device(on("auto")) == torch.device("cuda", 1)
    assert resolve_device(on("cuda")) == torch.device("cuda", 1)
    assert resolve_device(on("cuda:0")) == torch.device("cuda", 0)


def test_cuda_without_cuda_or_a_missing_gpu_is_a_one_line_error_naming_the_key(
    no_gpu: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(
        UsageError, match=r"^train\.device is 'cuda:1' but torch sees no CUDA device"
    ) as error:
        resolve_device(on("cuda:1"))
    assert "\n" not in str(error.value)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    with pytest.raises(UsageError, match=r"train\.device names cuda:2 but torch sees 2 CUDA device"):
        resolve_device(on("cuda:2"))


@pytest.mark.parametrize("device", ["gpu", "cuda:", "cuda:x", "CPU", "mps"])
def test_an_unknown_device_is_refused_naming_train_device(device: str) -> None:
    with pytest.raises(UsageError, match=r"train\.device.*must be auto, cpu, cuda or cuda:N"):
        on(device)
    with pytest.raises(UsageError, match=r"train\.device"):
        load_config("tiny", [f"train.device={device}"])


def test_the_process_group_is_nccl_on_gpus_and_gloo_on_the_cpu() -> None:
    assert process_group_backend(torch.device("cuda", 1)) == "nccl"
    assert process_group_backend(torch.device("cpu")) == "gloo"


def tensors_of(value: object) -> list[torch.Tensor]:
    """Every tensor in a batch (fields, lists, nested target dataclasses)."""
    if isinstance(value, torch.Tensor):
        return [value]
    if isinstance(value, list):
        return [t for item in value for t in tensors_of(item)]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return [t for field in dataclasses.fields(value) for t in tensors_of(getattr(value, field.name))]
    return []


def test_every_tensor_of_a_batch_moves_to_the_device_and_the_identifiers_stay() -> None:
    config = load_config("tiny-tasks")  # every task: segmentation, prediction and past inputs too
    dataset = make_dataset(config, Path(TINY_DATA), "train")
    batch = collate([dataset[len(dataset) - 1], dataset[len(dataset) - 2]])
    assert batch.segmentation is not None and batch.prediction is not None and batch.past is not None
    moved = batch.to("meta")
    before, after = tensors_of(batch), tensors_of(moved)
    assert len(after) == len(before) > 20
    assert all(t.device.type == "meta" for t in after)
    assert [(t.shape, t.dtype) for t in after] == [(t.shape, t.dtype) for t in before]
    assert (moved.sample_token, moved.scene_token, moved.timestamp_us) == (
        batch.sample_token,
        batch.scene_token,
        batch.timestamp_us,
    )
    # The CPU path: the same tensors, not copies.
    assert all(a is b for a, b in zip(tensors_of(batch.to("cpu")), before, strict=True))


def test_the_host_round_trip_is_a_no_op_on_the_cpu() -> None:
    maps = torch.arange(24, dtype=torch.float32).view(2, 3, 4)
    (host,) = torch_ops.to_host([maps])
    assert np.shares_memory(host, maps.numpy())
    assert torch_ops.to_device(maps, torch.device("cpu")) is maps
    out = torch_ops.host_empty((2, 3), torch.float32, torch.device("cpu"))
    assert out.dtype == torch.float32 and out.shape == (2, 3) and not out.is_pinned()


def test_the_round_trip_clock_counts_the_crates_calls_forward_and_backward(message_header) -> None:
    maps = {"high": torch.randn(4, 32, 32, requires_grad=True)}
    plans = torch_ops._plans([(0.0, 0.0, 0.3)], [(1.0, 0.0, 0.0)], (-8.0, 8.0, -8.0, 8.0, 0.5))
    before = torch_ops.ROUND_TRIPS.seconds
    torch.randn(256, 256) @ torch.randn(256, 256)  # the model's work: not counted
    assert torch_ops.ROUND_TRIPS.seconds == before
    _, received = torch_ops.transmit(maps, message_header)
    after_transmit = torch_ops.ROUND_TRIPS.seconds
    assert after_transmit > before
    warped = torch_ops._WarpFunction.apply(received["high"][None], plans)
    after_warp = torch_ops.ROUND_TRIPS.seconds
    assert after_warp > after_transmit
    warped.sum().backward()  # the adjoint warp is a round trip too
    assert torch_ops.ROUND_TRIPS.seconds > after_warp
    assert maps["high"].grad is not None


def test_bench_step_reports_the_device_and_the_exchange_share(run_rsdfm, tmp_path: Path) -> None:
    out = tmp_path / "step.json"
    args = ("bench", "step", "--config", "tiny", "--data", TINY_DATA, "--steps", 1, "--rounds", 1)
    result = run_rsdfm(*args, "--precision", "fp32", "--device", "cpu", "--json", out)
    assert result.returncode == 0, result.stderr
    results = json.loads(out.read_text())
    assert results["device"] == "cpu" and "peak_gpu_memory_bytes" not in results
    assert 0 < results["exchange_share"]["fp32"] < 1
    assert "exchange" in result.stdout.decode()


def test_bench_step_on_cuda_without_one_is_a_one_line_error(run_rsdfm, no_gpu: None) -> None:
    result = run_rsdfm("bench", "step", "--config", "tiny", "--data", TINY_DATA, "--device", "cuda")
    assert result.returncode != 0
    assert result.stderr.decode().strip().endswith("use cpu or auto")
    assert "train.device is 'cuda'" in result.stderr.decode()
