"""The exchange between UAVs: every peer feature a receiver fuses went through the crate.

Sender: its compressed maps (``high`` and ``low``, or ``full`` with HLFDC off) are encoded into one
wire message by :func:`rsdfm.codec.torch_ops.transmit` (crate encode → bytes → crate decode, with a
straight-through gradient in training), or (Where2comm's) only some cells of a map, as a sparse map
that arrives dense with its mask. Receiver: the decoded maps are moved from the sender's ground
frame into its own with the crate's SE(2) warp (:func:`rsdfm.codec.torch_ops.warp_tensor`, whose backward
is the crate's adjoint): ``high``/``full`` on the BEV grid, ``low`` on the coarse grid of the same extent
with resolution × M. The batched training/eval path (:class:`CrateExchange`) and a live session
(:func:`receive`) both use these functions. The batched path can also model what goes wrong on a link
(:class:`LinkFaults`: pose errors, lost messages) and fuse earlier keyframes' messages (:class:`Capture`),
for `rsdfm robustness`.

The network (:class:`rsdfm.models.RSDFM`) knows none of what a message says beyond its maps: sender ids,
altitudes, sequence numbers, stamps, the wire dtype and the bytes sent are the exchange's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, TypeVar

import torch
from torch import Tensor

from rsdfm.config import WireQuant
from rsdfm.geometry import BevGrid

RowT = TypeVar("RowT", int, Tensor)

if TYPE_CHECKING:
    from rsdfm.codec import Message
    from rsdfm.data.sample import PastFrames

#: Message tensors on the full-resolution grid: HLFDC's ``high``, the whole BEV ``full`` when HLFDC is
#: off, and a UAV's own ``bev`` (recorded, never sent); ``low`` lives on that grid pooled by the window M.
FULL_GRID_TENSORS = ("high", "full", "bev")
COARSE_GRID_TENSORS = ("low",)


def tensor_grid(name: str, grid: BevGrid, window: int) -> BevGrid:
    """The grid a message tensor lives on: ``low`` is ``high`` average-pooled by the window M, over
    ⌈Y/M⌉ × ⌈X/M⌉ coarse cells from the grid's (x_min, y_min) corner (where M does not divide the grid,
    the last ones reach past x_max and y_max)."""
    if name == "low":
        coarse = grid.resolution * window
        rows, cols = (-(-cells // window) for cells in grid.shape)
        return BevGrid(grid.x_min, grid.x_min + cols * coarse, grid.y_min, grid.y_min + rows * coarse, coarse)
    return grid


def peer_row(row: RowT, uavs: int, shift: int) -> RowT:
    """The row of UAV (i + shift) mod N of the frame whose UAV i is at ``row`` = b·N + i (an index or a
    tensor of them): ego row's peer ``shift``."""
    return row - row % uavs + (row % uavs + shift) % uavs


@dataclass(frozen=True)
class Sent:
    """One frame's messages from a batch of senders ``[V]``: wire bytes and the decoded maps."""

    messages: list[bytes]
    decoded: dict[str, Tensor]  # name → [V, C_k, Y_k, X_k] in each sender's ground frame


def check_bev_message(message: Message) -> None:
    """Check that a decoded message's maps lie on its header's grid, as a receiver needs to warp them.

    ``high``, ``full`` and ``bev`` must be ``[C, Y, X]`` with ``(Y, X)`` the header grid's cells; ``low``
    must be ``[C, ⌈Y/M⌉, ⌈X/M⌉]`` with M the header's window. Works on ``decode`` and ``decode_header``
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
            cells = (-(-rows // header.window), -(-cols // header.window))  # ⌈Y/M⌉ × ⌈X/M⌉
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
    quant: WireQuant = "f32",
    zstd_level: int = 0,
    mask: Tensor | None = None,
) -> Sent:
    """Encode every sender's maps into a message and decode it back, as the receivers will see it.

    Args:
        tensors: name → ``[V, C_k, Y_k, X_k]``, one row per sending UAV, in its ground frame.
        senders: ``[V]`` UAV ids; ``ground_pose``: ``[V, 3]``; ``altitude``: ``[V]``.
        mask: ``[V, Y, X]`` bool, the cells of ``grid`` each sender sends: its maps (all on ``grid``)
            travel as sparse maps of those cells, come back dense (zeros at the others) and bring their
            cells as ``<name>.cells`` ``[V, 1, Y, X]`` (1.0 sent, 0.0 not); None sends them whole.
    """
    from rsdfm.codec import CELLS_SUFFIX, Header
    from rsdfm.codec.torch_ops import transmit

    if not senders:  # no message: the inputs themselves are the empty stacks of what one would hold
        empty = dict(tensors)
        if mask is not None:
            empty |= {name + CELLS_SUFFIX: maps[:, :1] for name, maps in tensors.items()}
        return Sent(messages=[], decoded=empty)
    messages: list[bytes] = []
    decoded: dict[str, list[Tensor]] = {}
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
        maps = {name: t[v] for name, t in tensors.items()}
        cells = None if mask is None else mask[v]
        data, received = transmit(maps, header, quant=quant, zstd_level=zstd_level, cells=cells)
        messages.append(data)
        for name, value in received.items():
            decoded.setdefault(name, []).append(value)
    return Sent(messages=messages, decoded={name: torch.stack(values) for name, values in decoded.items()})


@dataclass
class LinkFaults:
    """What goes wrong between the UAVs of a batched exchange, drawn from one generator seeded by ``seed``
    (the same seed, the same draws in the same order: an evaluation is reproducible).

    Attributes:
        pose_sigma: σ of the error on every UAV's pose as it believes, sends and uses it (CoAlign, HEAL):
            per UAV and frame one draw of x, y ~ N(0, σ) metres and yaw ~ N(0, σ) degrees, added to the pose
            in its message's header as a sender and to the pose it warps into as a receiver, so that the
            relative pose of every pair is off. A UAV's own camera geometry (its BEV) stays true.
        loss_probability: chance that one directed message is dropped, independently of every other; a
            dropped message is absent from its receiver's fusion.
        seed: seed of the draws.
    """

    pose_sigma: float = 0.0
    loss_probability: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.pose_sigma >= 0:
            raise ValueError(f"pose_sigma must be ≥ 0, got {self.pose_sigma}")
        if not 0 <= self.loss_probability <= 1:
            raise ValueError(f"loss_probability must be in [0, 1], got {self.loss_probability}")
        self._generator = torch.Generator().manual_seed(self.seed)

    def pose_errors(self, uavs: tuple[int, ...]) -> Tensor | None:
        """``[*uavs, 3]`` float64 ``(dx m, dy m, dyaw rad)``, one per UAV of a frame; None (and nothing
        drawn) when σ is 0."""
        if self.pose_sigma == 0:
            return None
        errors = torch.randn(*uavs, 3, generator=self._generator, dtype=torch.float64) * self.pose_sigma
        return errors * torch.tensor([1.0, 1.0, math.pi / 180], dtype=torch.float64)

    def arrivals(self, receivers: int, peers: int) -> Tensor | None:
        """``[receivers, peers]`` bool, which directed messages arrive; None (and nothing drawn) when
        nothing is lost."""
        if self.loss_probability == 0:
            return None
        return torch.rand(receivers, peers, generator=self._generator) >= self.loss_probability


@dataclass(frozen=True)
class Capture:
    """What every sender of a batch last sent, when that is an earlier keyframe's message than the
    present (V2X-ViT's asynchronous setting): its maps as computed then, its pose and altitude then.

    Leading dimensions ``[B, N]`` (a frame of N UAVs per batch item); ``past`` holds the same for each of
    the batch's P past keyframes (``[B, P, N, …]``), for the prediction head's history, or is None.

    Attributes:
        maps: name → ``[B, N, C_k, Y_k, X_k]`` in each sender's ground frame at capture.
        ground_pose: ``[B, N, 3]`` each sender's ground pose at capture; altitude: ``[B, N]``.
    """

    maps: dict[str, Tensor]
    ground_pose: Tensor
    altitude: Tensor
    past: Capture | None = None

    def select(self, items: Tensor, keyframes: Tensor) -> Capture:
        """The captures ``[K, N, …]`` of the K past keyframes ``(items[k], keyframes[k])``."""
        if self.past is None:
            raise ValueError("this capture holds no past keyframes")
        past = self.past
        return Capture(
            {name: maps[items, keyframes] for name, maps in past.maps.items()},
            past.ground_pose[items, keyframes],
            past.altitude[items, keyframes],
        )


@dataclass(frozen=True)
class Inbox:
    """What the egos of a batch receive: N − 1 peer messages warped into each ego's frame and, when
    messages can be lost, which of them arrived.

    Attributes:
        messages: entry s − 1 maps each name to ``[B·N, C_k, Y_k, X_k]`` whose row b·N + i is what UAV
            (i + s) mod N of frame b sent, in UAV i's ground frame.
        arrived: ``[B·N, N − 1]`` bool, column s − 1 for entry s − 1; None: every message arrived.
    """

    messages: list[dict[str, Tensor]]
    arrived: Tensor | None = None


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
        zstd_level: zstd level of the payload (0: uncompressed).
        seq, stamp_ns: the frame sequence and timestamp written into the headers.
        faults: pose errors and message loss (None: an ideal link).
        captured: what the senders send instead of the present frame's maps (None: the present's),
            warped from their poses at capture into the receivers' present poses.
        message_bytes: wire size of every message sent so far.
        link_bytes: ``[B, N, N]`` int64, the bytes sent so far from UAV i to UAV j of frame b at
            ``[b, i, j]`` (zero on the diagonal).
        floats_per_message: floats of one message's maps as sent (before quantisation).
    """

    altitude: Tensor
    quant: WireQuant = "f32"
    zstd_level: int = 0
    seq: int = 0
    stamp_ns: int = 0
    faults: LinkFaults | None = None
    captured: Capture | None = None
    message_bytes: list[int] = field(default_factory=list, init=False)
    link_bytes: Tensor = field(init=False)
    floats_per_message: int = field(default=0, init=False)

    def for_past(self, past: PastFrames, items: Tensor, keyframes: Tensor) -> CrateExchange:
        """The exchange of the K past keyframes ``(items[k], keyframes[k])`` of the batch: the same wire
        dtype and faults (their draws go on), those keyframes' altitudes and captures, and its own count
        of the bytes sent."""
        captured = None if self.captured is None else self.captured.select(items, keyframes)
        altitude = past.altitude[items, keyframes]
        return CrateExchange(
            altitude, quant=self.quant, zstd_level=self.zstd_level, faults=self.faults, captured=captured
        )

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

    def __call__(
        self,
        maps: dict[str, Tensor],
        ground_pose: Tensor,
        grid: BevGrid,
        window: int,
        *,
        receivers: Tensor | None = None,
        warp: bool = True,
        mask: Tensor | None = None,
    ) -> Inbox:
        """Send every UAV's ``maps`` (name → ``[B·N, C_k, Y_k, X_k]`` in its ground frame, on ``grid``
        and its window-``window`` coarse grid) from ``ground_pose [B, N, 3]`` (or, with ``captured``, the
        captured maps from the poses at capture); return what the egos receive, in their present frames.

        Args:
            receivers: ``[B, N, N]`` bool, ``[b, i, j]``: UAV i of frame b sends to UAV j (unicast); None
                sends to every peer. A UAV that sends to nobody encodes nothing and is charged nothing.
            warp: False for tensors that are not BEV maps (e.g. a handshake's ``query [B·N, D, 1, 1]``): they
                reach the receivers as decoded, in no frame.
            mask: ``[B·N, Y, X]`` bool, the cells of ``grid`` each UAV sends (Where2comm's): every map
                (all on ``grid``) travels as a sparse map of those cells (``docs/wire-format.md`` §4.1) and
                arrives dense, zeros at the cells not sent, with ``<name>.cells`` ``[B·N, 1, Y, X]``, the
                sender's mask as its message gives it (1.0 sent), warped like the map. None: whole maps.

        Returns the :class:`Inbox`: entry s − 1 of its messages maps each name to ``[B·N, C_k, …]`` whose
        row b·N + i is what UAV (i + s) mod N of frame b sent to UAV i, in UAV i's ground frame; zeros
        where nothing reached UAV i (not sent to it, or lost), which ``arrived`` marks.
        """
        batch, uavs = ground_pose.shape[:2]
        sender_pose, receiver_pose, altitude = ground_pose, ground_pose, self.altitude
        if self.captured is not None and mask is not None:
            raise ValueError("a capture holds whole maps, not the cells a sender chose to send")
        if self.captured is not None:
            if set(maps) != set(self.captured.maps):
                raise ValueError(
                    f"the capture holds {sorted(self.captured.maps)}, this exchange sends {sorted(maps)}"
                )
            maps = {name: t.flatten(0, 1) for name, t in self.captured.maps.items()}
            sender_pose, altitude = self.captured.ground_pose, self.captured.altitude
        errors = None if self.faults is None else self.faults.pose_errors((batch, uavs))
        if errors is not None:  # UAV i's one belief of its pose in this frame, as sender and as receiver
            sender_pose, receiver_pose = sender_pose.double() + errors, receiver_pose.double() + errors
        flat_sender, flat_receiver = sender_pose.reshape(-1, 3), receiver_pose.reshape(-1, 3)
        links = self._links(receivers, batch, uavs)
        rows = links.any(dim=2).flatten().nonzero().flatten()  # the UAVs that send anything
        sent = send(
            {name: tensor[rows] for name, tensor in maps.items()},
            senders=[int(row) % uavs for row in rows],
            ground_pose=flat_sender[rows],
            altitude=altitude.reshape(-1)[rows],
            grid=grid,
            window=window,
            seq=self.seq,
            stamp_ns=self.stamp_ns,
            quant=self.quant,
            zstd_level=self.zstd_level,
            mask=None if mask is None else mask[rows.to(mask.device)],
        )
        sizes = torch.zeros(batch * uavs, dtype=torch.int64)
        sizes[rows] = torch.tensor([len(m) for m in sent.messages], dtype=torch.int64)
        self.link_bytes += links * sizes.view(batch, uavs, 1)
        self.message_bytes += [len(m) for m in sent.messages]
        self.floats_per_message = _floats_sent(maps, mask, rows)
        decoded = {name: _scatter_rows(values, rows, batch * uavs) for name, values in sent.decoded.items()}
        received: list[dict[str, Tensor]] = []
        delivered: list[Tensor] = []
        for shift in range(1, uavs):
            # Peer `shift` of ego (b, i) is UAV (i + shift) mod N of the same frame.
            peer = peer_row(torch.arange(batch * uavs), uavs, shift)
            sent_to_ego = links.flatten()[peer * uavs + torch.arange(batch * uavs) % uavs]
            delivered.append(sent_to_ego)
            message = {name: values[peer] for name, values in decoded.items()}
            if warp:
                message = warp_to_receivers(message, flat_sender[peer], flat_receiver, grid, window)
            received.append(message)
        arrived = (
            torch.stack(delivered, dim=1) if delivered else torch.ones(batch * uavs, 0, dtype=torch.bool)
        )
        lost = None if self.faults is None else self.faults.arrivals(batch * uavs, uavs - 1)
        if lost is not None:
            arrived = arrived & lost
        if bool(arrived.all()):
            return Inbox(received)
        received = [
            {name: _keep_rows(values, arrived[:, s]) for name, values in message.items()}
            for s, message in enumerate(received)
        ]
        return Inbox(received, arrived)

    def send_lists(
        self, tensors: Sequence[dict[str, Tensor]], ground_pose: Tensor, grid: BevGrid
    ) -> list[list[dict[str, Tensor]]]:
        """Every UAV sends tensors of its own sizes that are not BEV maps (a box list) to every peer.

        ``tensors[b·N + i]`` is what UAV i of frame b sends, in its ground frame at ``ground_pose [B, N,
        3]``; each is one message (f32 whatever ``quant`` says: coordinates are not features to quantise;
        ``zstd_level`` applies), charged to every link. Nothing is warped: a receiver transforms what it
        reads with the header's pose.

        Returns, per ego e = b·N + i, entry s − 1: the decoded tensors that UAV (i + s) mod N sent.
        """
        if self.faults is not None or self.captured is not None:
            raise ValueError("lists travel over an ideal link of the present frame (no faults, no captures)")
        batch, uavs = ground_pose.shape[:2]
        if len(tensors) != batch * uavs:
            raise ValueError(f"expected {batch * uavs} rows of tensors, got {len(tensors)}")
        poses, heights = ground_pose.reshape(-1, 3), self.altitude.reshape(-1)
        links = self._links(None, batch, uavs)
        decoded: list[dict[str, Tensor]] = []
        for row, values in enumerate(tensors):
            sent = send(
                {name: value[None] for name, value in values.items()},
                senders=[row % uavs],
                ground_pose=poses[row : row + 1],
                altitude=heights[row : row + 1],
                grid=grid,
                window=1,
                seq=self.seq,
                stamp_ns=self.stamp_ns,
                zstd_level=self.zstd_level,
            )
            size = len(sent.messages[0])
            self.message_bytes.append(size)
            self.link_bytes[row // uavs, row % uavs] += links[row // uavs, row % uavs] * size
            decoded.append({name: value[0] for name, value in sent.decoded.items()})
        return [[decoded[peer_row(e, uavs, shift)] for shift in range(1, uavs)] for e in range(batch * uavs)]

    def _links(self, receivers: Tensor | None, batch: int, uavs: int) -> Tensor:
        """``[B, N, N]`` bool: which UAV sends to which in one call (never to itself)."""
        others = ~torch.eye(uavs, dtype=torch.bool).expand(batch, uavs, uavs)
        if receivers is None:
            return others
        if receivers.shape != (batch, uavs, uavs):
            raise ValueError(f"receivers must be [{batch}, {uavs}, {uavs}], got {list(receivers.shape)}")
        return receivers.bool().cpu() & others


def _floats_sent(maps: dict[str, Tensor], mask: Tensor | None, rows: Tensor) -> int:
    """Floats of one message's maps as sent: every value of them, or with ``mask`` their C values at each
    cell the mean sender of ``rows`` sent."""
    if mask is None:
        return sum(t[0].numel() for t in maps.values())
    if not len(rows):
        return 0
    cells = mask[rows.to(mask.device)].flatten(1).sum(dim=1).double().mean()
    return round(sum(t.shape[1] for t in maps.values()) * float(cells))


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
