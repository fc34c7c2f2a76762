# The cpu model trained with int8 on the wire (per-channel affine, straight-through gradient).
base: cpu
train: {wire_quant: int8}
