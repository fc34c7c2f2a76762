"""The composed model: the batched path equals the one-UAV-at-a-time path through the crate, and a batch of
frames equals its frames run one by one."""

from __future__ import annotations

import pytest
import torch

from conftest import peer_message
from model_helpers import uav_rig
from rsdfm.config import RunConfig, load_config
from rsdfm.data import CLASSES
from rsdfm.models import build_model
from rsdfm.models.exchange import CrateExchange
from rsdfm.models.message import receive

VARIANTS = {
    "tiny": (),
    "tiny-no-hlfdc": ("model.collaboration.hlfdc.enabled=false",),
    "tiny-ego-col": ("model.collaboration.hlfdc.ego_candidate=col",),
}


@pytest.fixture(scope="module", params=list(VARIANTS))
def setup(request: pytest.FixtureRequest) -> tuple:
    config = load_config("tiny", VARIANTS[request.param])
    torch.manual_seed(0)
    model = build_model(config).eval()
    inputs, altitude = frames(config, seeds=(0,))
    return config, model, inputs, altitude


def frames(config: RunConfig, seeds: tuple[int, ...]) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
    """One frame of 5 UAVs per seed (a different rig and images each): the camera inputs
    ``images [B, N, 3, H, W]``, ``intrinsics``, ``cam_to_world``, ``ground_pose``, and ``altitude [B, N]``."""
    enc = config.model.encoder
    rigs = [uav_rig(enc.image_width, enc.image_height, seed=seed) for seed in seeds]
    generator = torch.Generator().manual_seed(len(seeds))
    images = torch.rand(len(seeds), 5, 3, enc.image_height, enc.image_width, generator=generator)
    stacked = {k: torch.stack([rig[k] for rig in rigs]) for k in rigs[0]}
    inputs = (images, *(stacked[k] for k in ("intrinsics", "cam_to_world", "ground_pose")))
    return inputs, stacked["altitude"]


def test_shapes_and_what_went_over_the_wire(setup: tuple) -> None:
    config, model, inputs, altitude = setup
    exchange = CrateExchange(altitude)
    with torch.no_grad():
        heads = model(*inputs, modes=("no_collab", "rsdfm"), exchange=exchange)
    uavs = inputs[0].shape[1]
    channels, (rows, cols), window = (
        config.model.channels,
        model.grid.shape,
        config.model.collaboration.hlfdc.window,
    )
    # HLFDC: high [C/2, Y, X] + low [C/2, Y/M, X/M]; without it the full [C, Y, X].
    floats = channels // 2 * (rows * cols + rows // window * cols // window)
    assert exchange.floats_per_message == (
        floats if config.model.collaboration.hlfdc.enabled else channels * rows * cols
    )
    assert len(exchange.message_bytes) == uavs
    # The wire carries the sent floats as f32 plus a small header and tensor table.
    payload = 4 * exchange.floats_per_message
    assert all(payload < size < payload + 1024 for size in exchange.message_bytes)
    assert set(heads) == {"no_collab", "rsdfm"}
    for outputs in heads.values():
        assert outputs["heatmap"].shape == (uavs, len(CLASSES), *model.grid.shape)


def test_one_uav_at_a_time_through_encoded_bytes_equals_the_batched_path(setup: tuple) -> None:
    _, model, (images, intrinsics, cam_to_world, ground_pose), altitude = setup
    with torch.no_grad():
        batched = model(
            images,
            intrinsics,
            cam_to_world,
            ground_pose,
            modes=("no_collab", "rsdfm"),
            exchange=CrateExchange(altitude),
        )
        uavs = images.shape[1]
        bevs, messages = [], []
        for i in range(uavs):
            bev = model.encode_view(images[:, i], intrinsics[:, i], cam_to_world[:, i], ground_pose[:, i])
            sent = model.compress(bev)
            tensors = {name: t[0].numpy() for name, t in sent.items()}
            pose, height = ground_pose[0, i], float(altitude[0, i])
            messages.append(peer_message(tensors, i, pose, height, model.grid.as_tuple(), model.window))
            bevs.append(bev)
        for ego in range(uavs):
            received = [
                receive(messages[j], ground_pose[0, ego].double().tolist()) for j in range(uavs) if j != ego
            ]
            alone = model.heads(model.fuse(bevs[ego], []))
            together = model.heads(model.fuse(bevs[ego], received))
            for name in together:
                torch.testing.assert_close(
                    together[name][0], batched["rsdfm"][name][ego], atol=1e-4, rtol=1e-4
                )
                torch.testing.assert_close(
                    alone[name][0], batched["no_collab"][name][ego], atol=1e-4, rtol=1e-4
                )


def test_a_batch_of_frames_equals_its_frames_one_at_a_time(setup: tuple) -> None:
    """B = 3 frames (each its own rig) in one call give what three B = 1 calls give, message for message."""
    config, model, _, _ = setup
    inputs, altitude = frames(config, seeds=(1, 2, 3))
    modes = ("no_collab", "rsdfm")
    together = CrateExchange(altitude, quant="int8")
    with torch.no_grad():
        batched = model(*inputs, modes=modes, exchange=together)
        uavs = inputs[0].shape[1]
        for b in range(3):
            alone = CrateExchange(altitude[b : b + 1], quant="int8")
            single = model(*(t[b : b + 1] for t in inputs), modes=modes, exchange=alone)
            assert alone.message_bytes == together.message_bytes[b * uavs : (b + 1) * uavs]
            for mode in modes:
                for name, maps in single[mode].items():
                    torch.testing.assert_close(
                        maps, batched[mode][name][b * uavs : (b + 1) * uavs], atol=1e-5, rtol=1e-5
                    )


def test_rsdfm_with_several_uavs_needs_an_exchange(setup: tuple) -> None:
    _, model, inputs, _ = setup
    with torch.no_grad(), pytest.raises(ValueError, match="needs an exchange"):
        model(*inputs, modes=("rsdfm",))


def test_gradients_reach_the_sender_through_the_crate(setup: tuple) -> None:
    _, model, inputs, altitude = setup
    model.train()
    try:
        heads = model(*inputs, modes=("rsdfm",), exchange=CrateExchange(altitude))
        # Only peers' features: ego 0's fused map depends on the other senders through the exchange.
        heads["rsdfm"]["heatmap"][0].sum().backward()
        hlfdc = model.collaboration.hlfdc
        sender_params = hlfdc.parameters() if hlfdc is not None else model.gbg.parameters()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in sender_params)
        assert model.collaboration.fusion.candidate_conv.weight.grad.abs().sum() > 0
    finally:
        model.zero_grad(set_to_none=True)
        model.eval()


def test_int8_on_the_wire_changes_values_but_keeps_shapes(setup: tuple) -> None:
    _, model, inputs, altitude = setup
    exact, quantised = CrateExchange(altitude), CrateExchange(altitude, quant="int8")
    with torch.no_grad():
        exact_heads = model(*inputs, modes=("rsdfm",), exchange=exact)
        quantised_heads = model(*inputs, modes=("rsdfm",), exchange=quantised)
    assert quantised.message_bytes[0] < exact.message_bytes[0] / 3
    difference = (exact_heads["rsdfm"]["heatmap"] - quantised_heads["rsdfm"]["heatmap"]).abs().max()
    assert 0 < difference < 0.5


def test_an_ego_fusing_its_own_f_col_uses_its_decoupled_maps_alone_without_peers() -> None:
    config = load_config("tiny", ("model.collaboration.hlfdc.ego_candidate=col",))
    torch.manual_seed(0)
    model = build_model(config).eval()
    bev = torch.randn(1, config.model.channels, *model.grid.shape)
    with torch.no_grad():
        own = model.compress(bev)
        expected = torch.cat([model.collaboration.upsampler(own["low"]), own["high"]], dim=1)
        torch.testing.assert_close(model.fuse(bev, []), expected)
        torch.testing.assert_close(model.fuse(bev, [], own), expected)
