"""BEV trajectory prediction metrics as FIERY and PowerBEV compute them: IoU and VPQ.

A sequence is the present and future keyframes of one ego in one sample, maps ``[T, Y, X]`` with the
values of :mod:`rsdfm.metrics.segmentation` (instance ids, optional semantic classes and void mask) in the
present ego's ground frame; a predicted id is the same object at every t.

- IoU: pixel intersection over union of each class, pooled over every frame of every sequence.
- VPQ: FIERY's ``PanopticMetric(temporally_consistent=True)``, which PowerBEV reports as VPQ. Frames are
  matched as in segmentation (same class, IoU > 0.5), and within a sequence each GT instance remembers the
  predicted id it last matched: a match to a different predicted id (an ID switch) counts one FN and one FP
  instead of a TP, and the new id is remembered. TP, FP, FN and ΣIoU are pooled over every frame, sequence,
  ego and sample, then ``VPQ = ΣIoU / (TP + FP/2 + FN/2)``, a fraction in [0, 1] (0 with nothing to count).

The paper writes VPQ as ``Σ_t ΣIoU_t / (TP_t + FP_t/2 + FN_t/2)``, a sum over the T frames that is not
normalised and can exceed 1; the ``VPQ`` reported here is FIERY's and PowerBEV's pooled value above.
Likewise its IoU equation averages per-frame IoUs over t, where PowerBEV's ``IntersectionOverUnion`` (and
this module) pools the cell counts of every frame and sample before dividing.
The short range crops every frame: ``crop=central_half``.
"""

from __future__ import annotations

from typing import ClassVar

from rsdfm.metrics.segmentation import LabelledMaps, PooledMetric


class PredictionMetric(PooledMetric):
    """BEV trajectory prediction over any number of sequences: ``{"IoU", "VPQ"}``.

    ``update`` takes maps ``[..., T, Y, X]`` over the present and future frames, every leading index one
    sequence (one ego in one sample).
    """

    KEYS: ClassVar[dict[str, str]] = {"IoU": "IoU", "VPQ": "PQ"}
    FRAME_DIMS = 3

    def count(self, maps: LabelledMaps) -> None:
        n_sequences, n_frames = maps.gt_instance.shape[:2]
        for sequence in range(n_sequences):
            id_mapping: dict[int, int] = {}  # GT id → the predicted id it last matched, within one sequence
            for t in range(n_frames):
                self.add_frame(sequence, maps.cells((sequence, t)), id_mapping)
