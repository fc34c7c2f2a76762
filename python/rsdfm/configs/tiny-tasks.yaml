# The tiny model with all three tasks, for tests and smoke runs: instance segmentation, and prediction
# from the present and 1 past keyframe over 2 future ones, with slim heads.
base: tiny
data: {past_frames: 1, future_frames: 2}
model:
  tasks: [det, seg, pred]
  seg: {hidden: 8}
  pred: {hidden: 8, depth: 1}
