"""The exchange between UAVs: every peer feature a receiver fuses went through the crate.

Sender: its compressed maps (``high`` and ``low``, or ``full`` with HLFDC off) are encoded into one
wire message by :func:`rsdfm.codec.torch_ops.transmit` (crate encode → bytes → crate decode, with a
straight-through gradient in training). Receiver: the decoded maps are moved from the sender's ground
frame into its own with the crate's SE(2) warp (:func:`rsdfm.codec.torch_ops.warp_tensor`, whose backward
is the crate's adjoint): ``high``/``full`` on the BEV grid, ``low`` on the coarse grid of the same extent
with resolution × M. The batched training/eval path (:class:`CrateExchange`) and a live session
(:func:`receive`) both use these functions.

The network (:class:`rsdfm.models.RSDFM`) knows none of what a message says beyond its maps: sender ids,
altitudes, sequence numbers, stamps, the wire dtype and the bytes sent are the exchange's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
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
    # With no sender (V = 0) the inputs themselves are the empty stacks.
    stacked = {name: torch.stack(values) if values else tensors[name] for name, values in decoded.items()}
    return Sent(messages=messages, decoded=stacked)


@dataclass
class CrateExchange:
    """The exchange of a batch of B frames of N UAVs: every UAV sends its maps through the crate to the
    N − 1 other UAVs of its frame (or to those a call names), which warp them into their own ground frames.

    UAV i of frame b (row b·N + i of the maps) sends one message per call with sender id i, carrying its
    ground pose, ``altitude[b, i]``, ``seq`` and ``stamp_ns``; a method of several rounds or a handshake
    calls once per message. Each call appends the size of every message it encoded to ``message_bytes``
    (in row order), adds it to ``link_bytes`` on every link it travelled, and sets ``floats_per_message``.

    Attributes:
        altitude: ``[B, N]`` camera heights above ground written into the headers.
        quant: wire dtype of the maps (f32, f16, int8; straight-through gradient when quantised).
        seq, stamp_ns: the frame sequence and timestamp written into the headers.
        message_bytes: wire size of every message sent so far.
        link_bytes: ``[B, N, N]`` int64, the bytes sent so far from UAV i to UAV j of frame b at
            ``[b, i, j]`` (zero on the diagonal).
        floats_per_message: floats of one message's maps as sent (before quantisation).
    """

    altitude: Tensor
    quant: str = "f32"
    seq: int = 0
    stamp_ns: int = 0
    message_bytes: list[int] = field(default_factory=list, init=False)
    link_bytes: Tensor = field(init=False)
    floats_per_message: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        batch, uavs = self.altitude.shape
        self.link_bytes = torch.zeros(batch, uavs, uavs, dtype=torch.int64)

    @property
    def links(self) -> int:
        """The directed links of the batch: N · (N − 1) per frame."""
        batch, uavs = self.altitude.shape
        return batch * uavs * (uavs - 1)

    @property
    def bytes_per_link(self) -> float:
        """Mean bytes one sender put on one link per frame (every round and handshake so far); 0.0 for
        frames of one UAV, which have no link."""
        return int(self.link_bytes.sum()) / self.links if self.links else 0.0

    def for_frame(self, altitude: Tensor) -> CrateExchange:
        """The exchange of another frame of the same batch (e.g. a past keyframe's): the same wire dtype,
        that frame's ``altitude [B', N]``, and its own count of the bytes sent."""
        return CrateExchange(altitude, quant=self.quant)

    def __call__(
        self,
        maps: dict[str, Tensor],
        ground_pose: Tensor,
        grid: BevGrid,
        window: int,
        *,
        receivers: Tensor | None = None,
        warp: bool = True,
    ) -> list[dict[str, Tensor]]:
        """Send every UAV's ``maps`` (name → ``[B·N, C_k, Y_k, X_k]`` in its ground frame, on ``grid``
        and its window-``window`` coarse grid) from ``ground_pose [B, N, 3]``; return what the egos fuse.

        Args:
            receivers: ``[B, N, N]`` bool, ``[b, i, j]``: UAV i of frame b sends to UAV j (unicast); None
                sends to every peer. A UAV that sends to nobody encodes nothing and is charged nothing.
            warp: False for tensors that are not BEV maps (e.g. a handshake's ``query [B·N, D, 1, 1]``): they
                reach the receivers as decoded, in no frame.

        Returns N − 1 messages: entry s − 1 maps each name to ``[B·N, C_k, …]`` whose row b·N + i is what
        UAV (i + s) mod N of frame b sent, warped into UAV i's ground frame; zeros where it sent nothing
        to UAV i.
        """
        batch, uavs = ground_pose.shape[:2]
        flat_pose = ground_pose.reshape(-1, 3)
        links = self._links(receivers, batch, uavs)
        rows = links.any(dim=2).flatten().nonzero().flatten()  # the UAVs that send anything
        sent = send(
            {name: tensor[rows] for name, tensor in maps.items()},
            senders=[int(row) % uavs for row in rows],
            ground_pose=flat_pose[rows],
            altitude=self.altitude.reshape(-1)[rows],
            grid=grid,
            window=window,
            seq=self.seq,
            stamp_ns=self.stamp_ns,
            quant=self.quant,
        )
        sizes = torch.zeros(batch * uavs, dtype=torch.int64)
        sizes[rows] = torch.tensor([len(m) for m in sent.messages], dtype=torch.int64)
        self.link_bytes += links * sizes.view(batch, uavs, 1)
        self.message_bytes += [len(m) for m in sent.messages]
        self.floats_per_message = sum(t[0].numel() for t in maps.values())
        decoded = {name: _scatter_rows(values, rows, batch * uavs) for name, values in sent.decoded.items()}
        received = []
        for shift in range(1, uavs):
            # Peer `shift` of ego (b, i) is UAV (i + shift) mod N of the same frame.
            peer = torch.tensor([b * uavs + (i + shift) % uavs for b in range(batch) for i in range(uavs)])
            delivered = links.flatten()[peer * uavs + torch.arange(batch * uavs) % uavs]
            message = {name: _keep_rows(values[peer], delivered) for name, values in decoded.items()}
            if warp:
                message = warp_to_receivers(message, flat_pose[peer], flat_pose, grid, window)
            received.append(message)
        return received

    def _links(self, receivers: Tensor | None, batch: int, uavs: int) -> Tensor:
        """``[B, N, N]`` bool: which UAV sends to which in one call (never to itself)."""
        others = ~torch.eye(uavs, dtype=torch.bool).expand(batch, uavs, uavs)
        if receivers is None:
            return others
        if receivers.shape != (batch, uavs, uavs):
            raise ValueError(f"receivers must be [{batch}, {uavs}, {uavs}], got {list(receivers.shape)}")
        return receivers.bool().cpu() & others


def _scatter_rows(values: Tensor, rows: Tensor, total: int) -> Tensor:
    """``[R, …]`` values of ``rows`` placed in ``[total, …]`` zeros (nothing was sent from the others)."""
    if len(rows) == total:
        return values
    placed = values.new_zeros(total, *values.shape[1:])
    placed[rows.to(values.device)] = values
    return placed


def _keep_rows(values: Tensor, kept: Tensor) -> Tensor:
    """``values [P, …]`` with the rows where ``kept [P]`` is False zeroed (messages not delivered)."""
    if bool(kept.all()):
        return values
    return values * kept.to(values.device, values.dtype).view(-1, *[1] * (values.dim() - 1))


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
