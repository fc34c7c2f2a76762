# The `rsdfm demo` session: the committed tiny dataset, the shipped checkpoint, int8 + zstd level 1 on the
# wire (on the shipped model's messages level 1 is smaller than level 3, 43 851 vs 44 272 B a message,
# and faster: `rsdfm bench codec`), and a link of 4 MB/s with 20 ms latency and 2 % loss; a message must
# arrive within 250 ms of capture.
session:
  data: fixtures/airco-tiny
  split: val
  frames: 10
  checkpoint: fixtures/checkpoints/rsdfm-cpu.pt
  quant: int8
  zstd_level: 1
  link:
    bandwidth_bytes_per_s: 4000000.0
    latency_s: 0.02
    loss_probability: 0.02
    deadline_s: 0.25
    seed: 0
