"""Torch glue for the codec: the exchange path the model trains and runs through.

Nothing here computes a warp or a quantisation itself: :func:`warp_tensor` calls the crate's warp forward
and its exact adjoint backward, and :func:`transmit` round-trips tensors through real wire bytes, so that
training, evaluation and a live session exchange features by the same code (docs/design.md §1).

The crate reads and writes host memory, so maps on a GPU make a host round trip (:func:`to_host`,
:func:`to_device`): the device-to-host copies of a call are all queued before one wait, into page-locked
buffers; the results go back by asynchronous copies from page-locked buffers, which overlap the host's
next crate call. On the CPU both are no-ops (the tensors' own memory). :data:`ROUND_TRIPS` adds up the
time of every round trip, for the exchange's share of a training step (`rsdfm bench step`).
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any, Literal

import numpy as np
import torch

from rsdfm import codec
from rsdfm.geometry import BevGrid, relative_se2

PoseLike = Sequence[float] | np.ndarray | torch.Tensor
Pose = tuple[float, float, float]  # (x, y, yaw)
Poses = list[Pose]  # one per batch element


class RoundTripClock:
    """The seconds this process spent in the crate's host round trips (forward and backward alike): from
    the copies to the host to the copies back queued, not the wait for the maps' own kernels before."""

    def __init__(self) -> None:
        self.seconds = 0.0

    @contextmanager
    def timing(self, tensors: Sequence[torch.Tensor]) -> Iterator[None]:
        """Time the round trip of ``tensors`` in the ``with`` block, once their kernels are done."""
        wait_until_computed(tensors)
        started = time.perf_counter()
        try:
            yield
        finally:
            self.seconds += time.perf_counter() - started


#: Every round trip of this process; read it before and after the work to time.
ROUND_TRIPS = RoundTripClock()


def _poses(name: str, pose: PoseLike, batch: int | None) -> Poses:
    """One ``(x, y, yaw)`` per batch element from a pose ``[3]`` or per-element poses ``[B, 3]``."""
    array = (
        pose.detach().cpu().double().numpy() if isinstance(pose, torch.Tensor) else np.asarray(pose, float)
    )
    if array.shape == (3,):
        return [tuple(array.tolist())] * (batch or 1)
    if batch is not None and array.shape == (batch, 3):
        return [tuple(row) for row in array.tolist()]
    expected = "[3]" if batch is None else f"[3] or [{batch}, 3]"
    raise ValueError(f"{name} must have shape {expected}, got {list(array.shape)}")


def _plans(src: Poses, dst: Poses, grid: tuple[float, ...]) -> list[codec.WarpPlan]:
    """The crate's warp plan of every batch element, one built per distinct (sender, receiver) pose pair."""
    built: dict[tuple[Pose, Pose], codec.WarpPlan] = {}
    for pair in zip(src, dst, strict=True):
        if pair not in built:
            built[pair] = codec.WarpPlan(*pair, grid)
    return [built[pair] for pair in zip(src, dst, strict=True)]


def wait_until_computed(tensors: Sequence[torch.Tensor]) -> None:
    """Wait for the kernels that compute ``tensors`` when some are on a GPU (nothing to wait for on the
    CPU), so that :data:`ROUND_TRIPS` times the exchange, not the model."""
    for device in {t.device for t in tensors if t.device.type == "cuda"}:
        torch.cuda.current_stream(device).synchronize()


def to_host(tensors: Sequence[torch.Tensor]) -> list[np.ndarray]:
    """The values of ``tensors`` as host arrays for the crate, same shapes and dtypes: a CPU tensor's own
    memory (no copy); a GPU tensor copied into a page-locked buffer, every copy queued before one wait."""
    staged = []
    for tensor in tensors:
        tensor = tensor.detach()
        if tensor.device.type == "cuda":
            tensor = host_empty(tensor.shape, tensor.dtype, tensor.device).copy_(tensor, non_blocking=True)
        staged.append(tensor)
    wait_until_computed([t for t in tensors if t.device.type == "cuda"])
    return [t.numpy() for t in staged]


def host_empty(shape: Sequence[int], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """An uninitialised host tensor for a result bound for ``device``: page-locked for a GPU (its copy
    there is asynchronous); numpy's memory for the CPU, which backs large arrays with huge pages and
    reuses freed ones, so that a call faults in far fewer fresh pages than a ``torch.empty`` of the same
    size does (measured, issue 13)."""
    if device.type == "cuda":
        return torch.empty(tuple(shape), dtype=dtype, pin_memory=True)
    numpy_dtype = torch.empty(0, dtype=dtype).numpy().dtype
    return torch.from_numpy(np.empty(tuple(shape), numpy_dtype))


def to_device(host: torch.Tensor, device: torch.device) -> torch.Tensor:
    """A host tensor on ``device``: itself for the CPU; for a GPU an asynchronous copy from page-locked
    memory (staged there first if ``host`` is not), which the host's next work overlaps."""
    if device.type != "cuda":
        return host
    if not host.is_pinned():
        host = host_empty(host.shape, host.dtype, device).copy_(host)
    return host.to(device, non_blocking=True)


def _apply(plans: list[codec.WarpPlan], maps: torch.Tensor, adjoint: bool) -> torch.Tensor:
    """``plans[b]`` (or its adjoint) over element b of ``[B, C, Y, X]`` maps; same dtype and device.

    The crate writes every element straight into one output array (:func:`host_empty`), which the
    returned tensor shares on the CPU: one allocation per call, however many elements.
    """
    with ROUND_TRIPS.timing([maps]):
        (inputs,) = to_host([maps])
        out = host_empty(inputs.shape, maps.dtype, maps.device)
        outputs = out.numpy()
        if all(plan is plans[0] for plan in plans):
            # One pose pair for the whole batch: a single call over B·C channels shares the taps.
            work = [
                (plans[0], inputs.reshape(-1, *inputs.shape[2:]), outputs.reshape(-1, *outputs.shape[2:]))
            ]
        else:
            work = list(zip(plans, inputs, outputs, strict=True))
        for plan, element, into in work:
            (plan.apply_adjoint if adjoint else plan.apply)(element, out=into)
        return to_device(out, maps.device)


class _WarpFunction(torch.autograd.Function):
    """Forward: the crate's bilinear SE(2) warp; backward: the crate's exact adjoint of it, with the same
    plans (the taps are built once per pose pair for both)."""

    @staticmethod
    def forward(ctx: Any, features: torch.Tensor, plans: list[codec.WarpPlan]) -> torch.Tensor:
        ctx.plans = plans
        return _apply(plans, features, adjoint=False)

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, None]:
        if not ctx.needs_input_grad[0]:
            return None, None
        return _apply(ctx.plans, grad_out, adjoint=True), None


def warp_tensor(
    features: torch.Tensor, src_pose: PoseLike, dst_pose: PoseLike, grid: Sequence[float]
) -> torch.Tensor:
    """Differentiable SE(2) warp of BEV maps from the sender's ground frame into the receiver's.

    Args:
        features: ``[C, Y, X]`` or ``[B, C, Y, X]`` on ``grid`` in the sender's ground frame,
            float32 or float64 (bfloat16 / float16, as autocast makes them, are warped in float32 and
            returned in their dtype), on any device (computed on the CPU by the crate).
        src_pose, dst_pose: sender / receiver ground poses ``(x, y, yaw)`` in the world, ``[3]``, or
            ``[B, 3]`` for a batch whose elements come from different frames.
        grid: ``(x_min, x_max, y_min, y_max, resolution)``.

    Returns:
        The maps in the receiver's ground frame, same shape, dtype and device as ``features``.
        Gradients flow to ``features`` (through the crate's adjoint), not to the poses.
    """
    if features.dtype in (torch.bfloat16, torch.float16):
        return warp_tensor(features.float(), src_pose, dst_pose, grid).to(features.dtype)
    if features.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"warp_tensor takes floating-point features, got {features.dtype}")
    if features.dim() not in (3, 4):
        raise ValueError(f"features must be [C, Y, X] or [B, C, Y, X], got {list(features.shape)}")
    batched = features.dim() == 4
    batch = features.shape[0] if batched else None
    src, dst = _poses("src_pose", src_pose, batch), _poses("dst_pose", dst_pose, batch)
    maps = features if batched else features.unsqueeze(0)
    out = _WarpFunction.apply(maps, _plans(src, dst, tuple(float(v) for v in grid)))
    return out if batched else out.squeeze(0)


def grid_sample_theta(
    src_pose: Sequence[float], dst_pose: Sequence[float], grid: Sequence[float]
) -> np.ndarray:
    """The ``[2, 3]`` matrix under which torch computes the same warp as the crate.

    ``F.grid_sample(maps, F.affine_grid(theta, size, align_corners=False), padding_mode="zeros",
    align_corners=False)`` samples the sender map at T_src→dst⁻¹ p for every receiver cell centre p, as
    :func:`rsdfm.codec.warp` does. With align_corners=False the normalised coordinate u ∈ [-1, 1] of an axis
    spans the outer cell edges, so metric x = a·u + b with a = X·res / 2, b = x_min + a (and so for y);
    theta is that map, conjugating T⁻¹. The test suite uses it as the oracle and the benchmark as the
    baseline.
    """
    bev = BevGrid(*grid)
    rows, cols = bev.shape
    ax, ay = cols * bev.resolution / 2, rows * bev.resolution / 2
    to_metric = np.array([[ax, 0.0, bev.x_min + ax], [0.0, ay, bev.y_min + ay], [0.0, 0.0, 1.0]])
    receiver_to_sender = relative_se2(dst_pose, src_pose)  # T_src→dst⁻¹ = T_dst→src
    return (np.linalg.inv(to_metric) @ receiver_to_sender @ to_metric)[:2]


class _StraightThrough(torch.autograd.Function):
    """Value of the decoded tensor, gradient of the identity to the tensor that was encoded."""

    @staticmethod
    def forward(ctx: Any, sent: torch.Tensor, received: torch.Tensor) -> torch.Tensor:
        return received

    @staticmethod
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor, None]:
        return grad_out, None


def transmit(
    tensors: Mapping[str, torch.Tensor],
    header: codec.Header,
    *,
    quant: Literal["f32", "f16", "int8"] = "f32",
    zstd_level: int = 0,
    cells: torch.Tensor | None = None,
) -> tuple[bytes, dict[str, torch.Tensor]]:
    """Send tensors through the wire format and back: encode with the crate, decode the bytes.

    Args:
        tensors: named maps ``[C_k, Y_k, X_k]`` in the sender's ground frame (``high``, ``low``, ...).
        header, quant, zstd_level: as :func:`rsdfm.codec.encode`.
        cells: ``[Y, X]`` bool on the header's grid: every tensor (then a ``[C, Y, X]`` map on that grid)
            is sent as a sparse map of these cells only (``docs/wire-format.md`` §4.1, Where2comm's).

    Returns:
        ``(message bytes, decoded tensors)``. Each decoded tensor has the value the receiver sees (exact for
        ``f32``, quantised for ``f16`` / ``int8``), the input's dtype and device, and a straight-through
        gradient: the identity to the input. With ``cells``, a map is decoded dense, zero at the cells
        not sent (where its gradient is zero too), and ``<name>.cells`` ``[1, Y, X]`` is the mask the
        message says was sent (1.0 sent, 0.0 not).
    """
    with ROUND_TRIPS.timing([*tensors.values(), *([] if cells is None else [cells])]):
        return _transmit(tensors, header, quant, zstd_level, cells)


def _transmit(
    tensors: Mapping[str, torch.Tensor],
    header: codec.Header,
    quant: Literal["f32", "f16", "int8"],
    zstd_level: int,
    cells: torch.Tensor | None,
) -> tuple[bytes, dict[str, torch.Tensor]]:
    """:func:`transmit`'s host round trip."""
    # Bytes (an image blob) and masks keep their dtype (u8, bits on the wire); everything else is f32.
    wire = [t if t.dtype in (torch.uint8, torch.bool) else t.detach().float() for t in tensors.values()]
    host = to_host(wire if cells is None else [*wire, cells])
    arrays = dict(zip(tensors, host[: len(wire)], strict=True))
    if cells is not None:
        sent_cells = host[-1]
        arrays = {
            part: values
            for name, maps in arrays.items()
            for part, values in codec.gather_cells(name, maps, sent_cells).items()
        }
    data = codec.encode(arrays, header, quant=quant, zstd_level=zstd_level)
    message = codec.decode(data)
    decoded = message.tensors
    received = {}
    for name, sent in tensors.items():
        if cells is None:
            value = torch.from_numpy(decoded[name])
        else:
            value = torch.from_numpy(codec.scatter_cells(message, name))
            mask = to_device(torch.from_numpy(codec.cell_mask(message, name))[None], sent.device)
            mask = mask.to(sent.dtype)
            received[name + codec.CELLS_SUFFIX] = mask
            sent = sent * mask  # what was not sent has no gradient to give back
        value = to_device(value, sent.device).to(sent.dtype)
        received[name] = _StraightThrough.apply(sent, value) if sent.requires_grad else value
    return data, received
