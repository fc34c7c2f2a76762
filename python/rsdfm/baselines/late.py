"""Late collaboration: each UAV perceives alone and sends what it perceived; the ego merges the results.

Every UAV runs the single-agent model (the ``no_collab`` mode of a model trained alone) on its own view,
decodes its outputs with the model's post-processor (:mod:`rsdfm.models.postprocess`), and sends two
messages through the crate to every peer:

- ``detections [K, 11]`` (f32): its decoded boxes (x, y, z, w, l, h, yaw, vx, vy) in its ground frame,
  score and label. The ego moves them into its own frame (SE(2): centre, yaw, velocity), keeps those on
  its grid, and merges them with its own by class-wise circle NMS (:func:`circle_nms`).
- with the instance / prediction heads, their maps as probabilities, sent as a sparse map of the cells
  the sender sees as foreground (present or any future keyframe, probability > ½): ``seg_probability``
  (the classes' softmax), ``seg_centerness``, ``seg_offset``, ``pred_foreground`` and ``pred_flow``. The
  crate warps them into the ego frame; vectors (offset, flow) are then turned by the relative yaw. Per
  cell the ego takes the maps of the source (itself or a peer) with the highest foreground probability —
  the max of probabilities, with the vectors of the same source — and the max of the centerness.

The ego decodes the merged maps with the same post-processor (its instances and their future); its boxes
are the merged ones. Sending the foreground cells only loses nothing: a cell no source sees as foreground
(probability ≤ ½ everywhere) is background whichever source is chosen, since the background then has the
largest class probability.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import Tensor

from rsdfm.data import Batch
from rsdfm.geometry import BevGrid, relative_se2
from rsdfm.models import RSDFM
from rsdfm.models.exchange import CrateExchange, peer_row
from rsdfm.models.postprocess import DecodedOutputs, task_outputs

#: Probability above which a sender sees a cell as foreground (and sends it).
FOREGROUND = 0.5
#: Detection columns on the wire: the 9 box values, then score and label.
BOX_VALUES = 9


def relative_pose(sender: Tensor, receiver: Tensor) -> tuple[Tensor, Tensor]:
    """``(rotation [2, 2], translation [2])`` float64 taking points of the ground frame at pose
    ``sender [3]`` (x, y, yaw in the world) into the one at ``receiver [3]``."""
    transform = torch.from_numpy(relative_se2(sender.tolist(), receiver.tolist()))
    return transform[:2, :2], transform[:2, 2]


def transform_boxes(boxes: Tensor, rotation: Tensor, translation: Tensor) -> Tensor:
    """``boxes [K, 9]`` (x, y, z, w, l, h, yaw, vx, vy) in a sender's ground frame → the receiver's, with
    the ``[2, 2]`` rotation and ``[2]`` translation of :func:`relative_pose`."""
    moved = boxes.clone()
    rotation, translation = rotation.to(boxes.dtype), translation.to(boxes.dtype)
    moved[:, 0:2] = boxes[:, 0:2] @ rotation.T + translation
    moved[:, 7:9] = boxes[:, 7:9] @ rotation.T
    yaw = boxes[:, 6] + math.atan2(float(rotation[1, 0]), float(rotation[0, 0]))
    moved[:, 6] = torch.remainder(yaw + math.pi, 2 * math.pi) - math.pi
    return moved


def circle_nms(boxes: Tensor, scores: Tensor, labels: Tensor) -> Tensor:
    """Indices of the boxes kept, best first: a box is dropped when a better-scored box kept before it,
    of its class, has it within its footprint circle (radius max(w, l) / 2), as CenterPoint's circle
    NMS with the radius from the box's own size."""
    order = scores.argsort(descending=True, stable=True)
    ranked, classes = boxes[order], labels[order]
    radius = ranked[:, 3:5].amax(dim=1) / 2
    # covers[i, j]: box j lies within box i's circle and is of its class.
    covers = (torch.cdist(ranked[:, :2], ranked[:, :2]) < radius[:, None]) & (classes[:, None] == classes)
    kept = torch.ones(len(order), dtype=torch.bool)
    for i in range(len(order)):
        if kept[i]:
            kept[i + 1 :] &= ~covers[i, i + 1 :]
    return order[kept]


def detection_tensors(decoded: DecodedOutputs) -> dict[str, Tensor]:
    """One UAV's decoded detections as tensors: ``boxes [K, 9]`` and ``scores [K]`` float32 (the
    decoding's own precision), ``labels [K]`` int64."""
    return {
        "boxes": torch.from_numpy(decoded.boxes).float(),
        "scores": torch.from_numpy(decoded.scores).float(),
        "labels": torch.from_numpy(decoded.labels),
    }


def pack_detections(detection: dict[str, Tensor]) -> Tensor:
    """One UAV's detections (:func:`detection_tensors`) as the ``detections [K, 11]`` tensor it sends."""
    return torch.cat(
        [detection["boxes"], detection["scores"][:, None], detection["labels"][:, None].to(torch.float32)],
        dim=1,
    ).float()


def merge_detections(
    own: dict[str, Tensor], received: list[Tensor], moves: list[tuple[Tensor, Tensor]], grid: BevGrid
) -> dict[str, Tensor]:
    """An ego's detections merged with the peers' ``received [K_s, 11]`` (moved into its frame by each
    peer's :func:`relative_pose`, kept on its ``grid``) by :func:`circle_nms`."""
    boxes, scores, labels = [own["boxes"]], [own["scores"]], [own["labels"]]
    for rows, (rotation, translation) in zip(received, moves, strict=True):
        moved = transform_boxes(rows[:, :BOX_VALUES].to(own["boxes"].dtype), rotation, translation)
        inside = (
            (moved[:, 0] >= grid.x_min)
            & (moved[:, 0] < grid.x_max)
            & (moved[:, 1] >= grid.y_min)
            & (moved[:, 1] < grid.y_max)
        )
        boxes.append(moved[inside])
        scores.append(rows[inside, BOX_VALUES].to(own["scores"].dtype))
        labels.append(rows[inside, BOX_VALUES + 1].round().to(own["labels"].dtype))
    merged = torch.cat(boxes), torch.cat(scores), torch.cat(labels)
    kept = circle_nms(*merged)
    return {"boxes": merged[0][kept], "scores": merged[1][kept], "labels": merged[2][kept]}


def rotate_vectors(maps: Tensor, rotation: Tensor) -> Tensor:
    """``maps [P, V·2, Y, X]`` of V vectors (x, y) per cell turned by ``rotation [P, 2, 2]``."""
    vectors = maps.unflatten(1, (-1, 2))
    turned = torch.einsum("pij,pvjyx->pviyx", rotation.to(maps.dtype), vectors)
    return turned.flatten(1, 2)


class LateCollaboration:
    """Late collaboration of a model evaluated alone (see the module docstring).

    Calling it on a batch returns both modes' decoded outputs of every ego (an evaluation's
    :data:`~rsdfm.train.evaluation.RunModes`): ``no_collab``, each UAV alone, and ``rsdfm``, the merged
    results (the collaborative mode's name, whichever method runs it).
    """

    def __init__(self, model: RSDFM) -> None:
        self.model = model

    def sent_maps(self, outputs: dict[str, Tensor]) -> dict[str, Tensor]:
        """The probability maps one UAV sends, from its own outputs (``[B·N, C_k, Y, X]``)."""
        maps: dict[str, Tensor] = {}
        if self.model.instance_head is not None:
            seg = task_outputs(outputs, "seg")
            maps |= {
                "seg_probability": seg["segmentation"].softmax(dim=1),
                "seg_centerness": seg["centerness"],
                "seg_offset": seg["offset"],
            }
        if self.model.prediction_head is not None:
            pred = task_outputs(outputs, "pred")
            maps |= {
                "pred_foreground": pred["segmentation"].softmax(dim=2)[:, :, 1],
                "pred_flow": pred["flow"].flatten(1, 2),
            }
        return maps

    @staticmethod
    def foreground(maps: dict[str, Tensor]) -> Tensor:
        """``[P, K_t, Y, X]`` foreground probability of each task frame: the present's (the classes'
        sum) and each future keyframe's."""
        parts = []
        if "seg_probability" in maps:
            parts.append(maps["seg_probability"][:, 1:].sum(dim=1, keepdim=True))
        if "pred_foreground" in maps:
            parts.append(maps["pred_foreground"])
        return torch.cat(parts, dim=1)

    @torch.no_grad()
    def __call__(self, batch: Batch, exchange: CrateExchange) -> dict[str, list[DecodedOutputs]]:
        model = self.model
        if exchange.faults is not None or exchange.captured is not None:
            raise ValueError("late collaboration is evaluated over an ideal link of the present frame")
        inputs = batch.images, batch.intrinsics, batch.cam_to_world, batch.ground_pose
        outputs = model(*inputs, modes=("no_collab",), exchange=None, past=batch.past)["no_collab"]
        alone = model.decode(outputs)
        own = [detection_tensors(decoded) for decoded in alone]
        uavs = batch.ground_pose.shape[1]
        poses = batch.ground_pose.reshape(-1, 3)
        # moves[e][s - 1]: from the frame of ego e's peer s (UAV (i + s) mod N of its frame) into e's.
        moves = [
            [relative_pose(poses[peer_row(e, uavs, shift)], poses[e]) for shift in range(1, uavs)]
            for e in range(len(poses))
        ]

        received = exchange.send_lists(
            [{"detections": pack_detections(detection)} for detection in own], batch.ground_pose, model.grid
        )
        detections = [
            merge_detections(detection, [message["detections"] for message in inbox], ego_moves, model.grid)
            for detection, inbox, ego_moves in zip(own, received, moves, strict=True)
        ]
        maps = self.sent_maps(outputs)
        if not maps:
            return {"no_collab": alone, "rsdfm": with_detections(alone, detections)}
        cells = self.foreground(maps).amax(dim=1) > FOREGROUND
        inbox = exchange(maps, batch.ground_pose, model.grid, 1, mask=cells)
        sources = [maps]
        for s, message in enumerate(inbox.messages):
            rotation = torch.stack([ego_moves[s][0] for ego_moves in moves])
            turned = {name: value for name, value in message.items() if name in maps}
            for name in ("seg_offset", "pred_flow"):
                if name in turned:
                    turned[name] = rotate_vectors(turned[name], rotation)
            sources.append(turned)
        merged = model.decode(self.merge_maps(outputs, sources))
        return {"no_collab": alone, "rsdfm": with_detections(merged, detections)}

    def merge_maps(self, outputs: dict[str, Tensor], sources: list[dict[str, Tensor]]) -> dict[str, Tensor]:
        """The ego's outputs with the instance and prediction maps replaced by the per-cell choice among
        ``sources`` (its own maps first, then each peer's in its frame) of the highest foreground
        probability (logits: the log of the chosen probabilities, so that argmax decodes them)."""
        foreground = torch.stack([self.foreground(source) for source in sources])  # [S, P, K_t, Y, X]
        chosen = foreground.argmax(dim=0)  # [P, K_t, Y, X]
        merged = dict(outputs)

        def pick(name: str, first: int, frames: int) -> Tensor:
            """``name`` ``[P, frames · c, Y, X]`` from the source chosen at each of its task frames
            ``first …`` → ``[P, frames, c, Y, X]``."""
            stack = torch.stack([source[name] for source in sources])
            stack = stack.unflatten(2, (frames, -1))  # [S, P, frames, c, Y, X]
            index = chosen[:, first : first + frames, None].expand_as(stack[0])
            return stack.gather(0, index[None])[0]

        first = 0
        if "seg_probability" in sources[0]:
            merged["seg.segmentation"] = pick("seg_probability", first, 1)[:, 0].clamp_min(1e-12).log()
            merged["seg.offset"] = pick("seg_offset", first, 1)[:, 0]
            merged["seg.centerness"] = torch.stack([s["seg_centerness"] for s in sources]).amax(dim=0)
            first += 1
        if "pred_foreground" in sources[0]:
            steps = sources[0]["pred_foreground"].shape[1]
            probability = pick("pred_foreground", first, steps)[:, :, 0]
            logits = torch.stack([1 - probability, probability], dim=2).clamp_min(1e-12).log()
            merged["pred.segmentation"] = logits
            merged["pred.flow"] = pick("pred_flow", first, steps)
        return merged


def with_detections(
    decoded: list[DecodedOutputs], detections: list[dict[str, Tensor]]
) -> list[DecodedOutputs]:
    """Every ego's decoded outputs with its boxes replaced by ``detections`` (the merged ones)."""
    return [
        dataclasses.replace(
            ego,
            boxes=found["boxes"].double().numpy(),
            scores=found["scores"].double().numpy(),
            labels=found["labels"].numpy(),
        )
        for ego, found in zip(decoded, detections, strict=True)
    ]
