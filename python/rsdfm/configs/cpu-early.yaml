# Baseline early collaboration on the cpu model (same encoder, GBG, heads, data and training;
# rsdfm.baselines.early): each UAV sends its camera image as a JPEG with its intrinsics and pose; each
# ego lifts every view into its own ground frame and sum-pools them with its own (a multi-view GBG).
base: cpu
model:
  collaboration: {method: early}
