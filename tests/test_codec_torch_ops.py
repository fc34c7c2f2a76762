"""The torch exchange path: `warp_tensor` (crate forward, crate adjoint backward) and `transmit`."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rsdfm import codec
from rsdfm.codec.torch_ops import transmit, warp_tensor

GRID = (-3.0, 3.0, -2.0, 2.5, 0.75)  # 6 rows × 8 columns: small enough for gradcheck
SRC, DST = (0.4, -0.9, 0.6), (-0.3, 0.2, -0.2)


def test_warp_tensor_forward_is_the_crate_warp() -> None:
    features = torch.randn(3, 6, 8)
    out = warp_tensor(features, SRC, DST, GRID)
    assert out.dtype == torch.float32 and out.shape == features.shape
    assert np.array_equal(out.numpy(), codec.warp(features.numpy(), SRC, DST, GRID))


def test_warp_tensor_gradcheck_float64() -> None:
    features = torch.randn(2, 6, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: warp_tensor(f, SRC, DST, GRID), (features,))
    batched = torch.randn(2, 2, 6, 8, dtype=torch.float64, requires_grad=True)
    poses = torch.tensor([SRC, DST], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda f: warp_tensor(f, poses, poses.flip(0), GRID), (batched,))


def test_warp_tensor_backward_is_the_crate_adjoint() -> None:
    features = torch.randn(3, 6, 8, requires_grad=True)
    weights = torch.randn(3, 6, 8)
    (warp_tensor(features, SRC, DST, GRID) * weights).sum().backward()
    expected = codec.warp_adjoint(weights.numpy(), SRC, DST, GRID)
    assert np.array_equal(features.grad.numpy(), expected)


def test_warp_tensor_batches_with_shared_and_per_element_poses() -> None:
    batch = torch.randn(3, 2, 6, 8)
    shared = warp_tensor(batch, SRC, DST, GRID)
    for b in range(3):
        assert torch.equal(shared[b], warp_tensor(batch[b], SRC, DST, GRID))
    src = torch.tensor([SRC, DST, (1.0, 1.0, 1.0)])
    dst = torch.tensor([DST, SRC, (0.0, 0.0, 0.0)])
    each = warp_tensor(batch, src, dst, GRID)
    for b in range(3):
        assert torch.equal(each[b], warp_tensor(batch[b], src[b], dst[b], GRID))


def test_warp_tensor_backward_with_per_element_and_repeated_poses() -> None:
    """Elements 0 and 2 share a pose pair (and a plan): every gradient is its own element's adjoint."""
    batch = torch.randn(3, 2, 6, 8, requires_grad=True)
    weights = torch.randn(3, 2, 6, 8)
    src = torch.tensor([SRC, DST, SRC])
    dst = torch.tensor([DST, SRC, DST])
    out = warp_tensor(batch, src, dst, GRID)
    (out * weights).sum().backward()
    for b in range(3):
        pair = (tuple(src[b].tolist()), tuple(dst[b].tolist()))
        assert np.array_equal(out[b].detach().numpy(), codec.warp(batch[b].detach().numpy(), *pair, GRID))
        assert np.array_equal(batch.grad[b].numpy(), codec.warp_adjoint(weights[b].numpy(), *pair, GRID))


def test_warp_tensor_output_is_fresh_and_takes_non_contiguous_input() -> None:
    features = torch.randn(8, 6, 3).permute(2, 1, 0)  # [3, 6, 8], not contiguous
    assert not features.is_contiguous()
    out = warp_tensor(features, SRC, DST, GRID)
    assert out.is_contiguous() and out.data_ptr() != features.data_ptr()
    assert np.array_equal(out.numpy(), codec.warp(features.contiguous().numpy(), SRC, DST, GRID))


def test_warp_tensor_warps_half_precision_in_float32_and_keeps_its_dtype() -> None:
    features = torch.randn(2, 6, 8, dtype=torch.float64).to(torch.bfloat16).requires_grad_(True)
    out = warp_tensor(features, SRC, DST, GRID)
    assert out.dtype == torch.bfloat16
    expected = torch.from_numpy(codec.warp(features.detach().float().numpy(), SRC, DST, GRID))
    assert torch.equal(out.detach(), expected.to(torch.bfloat16))
    out.float().sum().backward()
    assert features.grad is not None and features.grad.dtype == torch.bfloat16


def test_warp_tensor_rejects_bad_input() -> None:
    with pytest.raises(TypeError, match="floating-point features"):
        warp_tensor(torch.zeros(1, 6, 8, dtype=torch.int32), SRC, DST, GRID)
    with pytest.raises(ValueError, match=r"\[C, Y, X\] or \[B, C, Y, X\]"):
        warp_tensor(torch.zeros(6, 8), SRC, DST, GRID)
    with pytest.raises(ValueError, match=r"src_pose must have shape \[3\] or \[2, 3\]"):
        warp_tensor(torch.zeros(2, 1, 6, 8), torch.zeros(3, 3), DST, GRID)


@pytest.mark.parametrize("quant", ["f32", "f16", "int8"])
def test_transmit_returns_the_decoded_values_with_a_straight_through_gradient(
    bev_tensors, message_header, quant: str
) -> None:
    sent = {name: torch.from_numpy(array).requires_grad_() for name, array in bev_tensors.items()}
    data, received = transmit(sent, message_header, quant=quant, zstd_level=3 if quant == "int8" else 0)

    message = codec.decode(data)
    assert message.header == message_header
    for name, tensor in received.items():
        assert np.array_equal(tensor.detach().numpy(), message.tensors[name])
        if quant == "f32":
            assert torch.equal(tensor, sent[name])

    weights = {name: torch.randn_like(tensor) for name, tensor in received.items()}
    sum((received[name] * weights[name]).sum() for name in received).backward()
    for name in sent:
        assert torch.equal(sent[name].grad, weights[name])


def test_transmit_keeps_dtype_and_needs_no_grad(bev_tensors, message_header) -> None:
    sent = {name: torch.from_numpy(array).double() for name, array in bev_tensors.items()}
    _, received = transmit(sent, message_header)
    for name, tensor in received.items():
        assert tensor.dtype == torch.float64 and not tensor.requires_grad
        assert torch.equal(tensor, sent[name].float().double())
