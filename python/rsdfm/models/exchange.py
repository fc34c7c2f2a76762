"""The exchange between UAVs: every peer feature a receiver fuses went through the crate.

Sender: its compressed maps (``high`` and ``low``, or ``full`` with HLFDC off) are encoded into one
wire message by :func:`rsdfm.codec.torch_ops.transmit` (crate encode → bytes → crate decode, with a
straight-through gradient in training). Receiver: the decoded maps are moved from the sender's ground
frame into its own with the crate's SE(2) warp (:func:`rsdfm.codec.torch_ops.warp_tensor`, whose backward
is the crate's adjoint): ``high``/``full`` on the BEV grid, ``low`` on the coarse grid of the same extent
with resolution × M. The batched training/eval path and a live session both use these functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from rsdfm.geometry import BevGrid

if TYPE_CHECKING:
    from rsdfm.codec import Message

#: Message tensors on the full-resolution grid: HLFDC's ``high``, the whole BEV ``full`` when HLFDC is
#: off, and a UAV's own ``bev`` (recorded, never sent); ``low`` lives on that grid pooled by the window M.
FULL_GRID_TENSORS = ("high", "full", "bev")
COARSE_GRID_TENSORS = ("low",)


def tensor_grid(name: str, grid: BevGrid, window: int) -> BevGrid:
    """The grid a message tensor lives on: ``low`` is ``high`` average-pooled by the window M."""
    if name == "low":
        return BevGrid(grid.x_min, grid.x_max, grid.y_min, grid.y_max, grid.resolution * window)
    return grid


@dataclass(frozen=True)
class Sent:
    """One frame's messages from a batch of senders ``[V]``: wire bytes and the decoded maps."""

    messages: list[bytes]
    decoded: dict[str, Tensor]  # name → [V, C_k, Y_k, X_k] in each sender's ground frame


def check_bev_message(message: Message) -> None:
    """Check that a decoded message's maps lie on its header's grid, as a receiver needs to warp them.

    ``high``, ``full`` and ``bev`` must be ``[C, Y, X]`` with ``(Y, X)`` the header grid's cells; ``low``
    must be ``[C, Y // M, X // M]`` with M the header's window. Works on ``decode`` and ``decode_header``
    results alike (it reads ``tensor_specs``). The codec does not call it: the wire format itself carries
    any named tensors.

    Raises:
        InvalidMessageError: a tensor of another name, another rank or another spatial shape.
    """
    from rsdfm import codec

    header = message.header
    rows, cols = codec.grid_shape(header.grid)  # a decoded header has a valid grid and a window ≥ 1
    for name, _, shape, _ in message.tensor_specs:
        if name in FULL_GRID_TENSORS:
            cells, where = (rows, cols), f"grid {header.grid}"
        elif name in COARSE_GRID_TENSORS:
            cells = (rows // header.window, cols // header.window)
            where = f"grid {header.grid} pooled by {header.window}"
        else:
            known = ", ".join(repr(n) for n in FULL_GRID_TENSORS + COARSE_GRID_TENSORS)
            raise codec.InvalidMessageError(f"tensor {name!r} is not a BEV map (expected {known})")
        if len(shape) != 3 or tuple(shape[1:]) != cells:
            raise codec.InvalidMessageError(
                f"tensor {name!r} has shape {list(shape)}, expected [C, {cells[0]}, {cells[1]}] on {where}"
            )


def send(
    tensors: dict[str, Tensor],
    *,
    senders: Sequence[int],
    ground_pose: Tensor,
    altitude: Tensor,
    grid: BevGrid,
    window: int,
    seq: int = 0,
    stamp_ns: int = 0,
    quant: str = "f32",
) -> Sent:
    """Encode every sender's maps into a message and decode it back, as the receivers will see it.

    Args:
        tensors: name → ``[V, C_k, Y_k, X_k]``, one row per sending UAV, in its ground frame.
        senders: ``[V]`` UAV ids; ``ground_pose``: ``[V, 3]``; ``altitude``: ``[V]``.
    """
    from rsdfm.codec import Header
    from rsdfm.codec.torch_ops import transmit

    messages: list[bytes] = []
    decoded: dict[str, list[Tensor]] = {name: [] for name in tensors}
    poses = ground_pose.detach().double().cpu().tolist()
    heights = altitude.detach().double().cpu().tolist()
    for v, sender in enumerate(senders):
        header = Header(
            sender=sender,
            seq=seq,
            stamp_ns=stamp_ns,
            pose=poses[v],
            altitude=heights[v],
            grid=grid.as_tuple(),
            window=window,
        )
        data, received = transmit({name: t[v] for name, t in tensors.items()}, header, quant=quant)
        messages.append(data)
        for name, value in received.items():
            decoded[name].append(value)
    return Sent(messages=messages, decoded={name: torch.stack(values) for name, values in decoded.items()})


def warp_to_receivers(
    decoded: dict[str, Tensor], sender_pose: Tensor, receiver_pose: Tensor, grid: BevGrid, window: int
) -> dict[str, Tensor]:
    """Move decoded maps ``[P, C_k, Y_k, X_k]`` from each sender's frame into its receiver's.

    Row p of every tensor is a message from the UAV at ``sender_pose[p]`` to the one at ``receiver_pose[p]``.
    """
    from rsdfm.codec.torch_ops import warp_tensor

    return {
        name: warp_tensor(maps, sender_pose, receiver_pose, tensor_grid(name, grid, window).as_tuple())
        for name, maps in decoded.items()
    }


def receive(data: bytes, ego_pose: Sequence[float], device: torch.device | str = "cpu") -> dict[str, Tensor]:
    """A live receiver's path for one message: crate decode, then the warp into the ego frame.

    Returns name → ``[1, C_k, Y_k, X_k]`` in the ego's ground frame, ready for :meth:`RSDFM.fuse`.
    """
    from rsdfm import codec

    message = codec.decode(data)
    header = message.header
    grid = BevGrid(*header.grid)
    decoded = {name: torch.from_numpy(array)[None].to(device) for name, array in message.tensors.items()}
    sender_pose = torch.tensor(header.pose, dtype=torch.float64)
    return warp_to_receivers(
        decoded, sender_pose, torch.as_tensor(ego_pose, dtype=torch.float64), grid, header.window
    )
