"""The composed model: the batched path equals the one-UAV-at-a-time path through the crate."""

from __future__ import annotations

import pytest
import torch

from model_helpers import uav_rig
from rsdfm import codec
from rsdfm.config import load_config
from rsdfm.models import build_model
from rsdfm.models.exchange import receive


@pytest.fixture(scope="module", params=["tiny", "tiny-no-hlfdc", "tiny-ego-col"])
def setup(request: pytest.FixtureRequest) -> tuple:
    config = load_config("tiny")
    if request.param == "tiny-no-hlfdc":
        config.model.hlfdc.enabled = False
    if request.param == "tiny-ego-col":
        config.model.hlfdc.ego_candidate = "col"
    torch.manual_seed(0)
    model = build_model(config).eval()
    enc = config.model.encoder
    rig = uav_rig(enc.image_width, enc.image_height)
    images = torch.rand(1, len(rig["altitude"]), 3, enc.image_height, enc.image_width)
    inputs = (images, *(rig[k][None] for k in ("intrinsics", "cam_to_world", "ground_pose", "altitude")))
    return config, model, inputs


def test_shapes_and_transmission_ratio(setup: tuple) -> None:
    config, model, inputs = setup
    with torch.no_grad():
        out = model(*inputs, modes=("no_collab", "rsdfm"))
    uavs = inputs[0].shape[1]
    ratio = 0.5 + 0.5 / config.model.hlfdc.window**2 if config.model.hlfdc.enabled else 1.0
    assert out.transmission_ratio == pytest.approx(ratio)
    assert len(out.message_bytes) == uavs
    # The wire carries the sent floats as f32 plus a small header and tensor table.
    payload = 4 * out.floats_sent_per_message
    assert all(payload < size < payload + 1024 for size in out.message_bytes)
    for heads in out.heads.values():
        assert heads["heatmap"].shape == (uavs, len(config.model.classes), *model.grid.shape)


def test_one_uav_at_a_time_through_encoded_bytes_equals_the_batched_path(setup: tuple) -> None:
    _, model, (images, intrinsics, cam_to_world, ground_pose, altitude) = setup
    with torch.no_grad():
        batched = model(images, intrinsics, cam_to_world, ground_pose, altitude, modes=("no_collab", "rsdfm"))
        uavs = images.shape[1]
        bevs, messages = [], []
        for i in range(uavs):
            bev = model.encode_view(images[:, i], intrinsics[:, i], cam_to_world[:, i], ground_pose[:, i])
            sent = model.compress(bev)
            messages.append(
                codec.encode(
                    {name: t[0].numpy() for name, t in sent.items()},
                    codec.Header(
                        sender=i,
                        seq=0,
                        stamp_ns=0,
                        pose=tuple(ground_pose[0, i].double().tolist()),
                        altitude=float(altitude[0, i]),
                        grid=model.grid.as_tuple(),
                        window=model.window,
                    ),
                )
            )
            bevs.append(bev)
        for ego in range(uavs):
            received = [
                receive(messages[j], ground_pose[0, ego].double().tolist()) for j in range(uavs) if j != ego
            ]
            alone = model.heads(model.fuse(bevs[ego], []))
            together = model.heads(model.fuse(bevs[ego], received))
            for name in together:
                torch.testing.assert_close(
                    together[name][0], batched.heads["rsdfm"][name][ego], atol=1e-4, rtol=1e-4
                )
                torch.testing.assert_close(
                    alone[name][0], batched.heads["no_collab"][name][ego], atol=1e-4, rtol=1e-4
                )


def test_gradients_reach_the_sender_through_the_crate(setup: tuple) -> None:
    _, model, inputs = setup
    model.train()
    try:
        out = model(*inputs, modes=("rsdfm",))
        # Only peers' features: ego 0's fused map depends on the other senders through the exchange.
        out.heads["rsdfm"]["heatmap"][0].sum().backward()
        sender_params = model.hlfdc.parameters() if model.hlfdc is not None else model.gbg.parameters()
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in sender_params)
        assert model.fusion.candidate_conv.weight.grad.abs().sum() > 0
    finally:
        model.zero_grad(set_to_none=True)
        model.eval()


def test_int8_on_the_wire_changes_values_but_keeps_shapes(setup: tuple) -> None:
    _, model, inputs = setup
    with torch.no_grad():
        exact = model(*inputs, modes=("rsdfm",))
        quantised = model(*inputs, modes=("rsdfm",), quant="int8")
    assert quantised.message_bytes[0] < exact.message_bytes[0] / 3
    difference = (exact.heads["rsdfm"]["heatmap"] - quantised.heads["rsdfm"]["heatmap"]).abs().max()
    assert 0 < difference < 0.5


def test_an_ego_fusing_its_own_f_col_uses_its_decoupled_maps_alone_without_peers() -> None:
    config = load_config("tiny")
    config.model.hlfdc.ego_candidate = "col"
    torch.manual_seed(0)
    model = build_model(config).eval()
    bev = torch.randn(1, config.model.channels, *model.grid.shape)
    with torch.no_grad():
        own = model.compress(bev)
        expected = torch.cat([model.upsampler(own["low"]), own["high"]], dim=1)
        torch.testing.assert_close(model.fuse(bev, []), expected)
        torch.testing.assert_close(model.fuse(bev, [], own), expected)
