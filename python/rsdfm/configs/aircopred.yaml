# The paper's model (from `paper`: Swin-T, GBG, HLFDC, detection + segmentation + prediction) on DHD's data
# settings for Air-Co-Pred (WangzcBruce/DHD: dhd/config.py, dhd/config/dhd.yml, dhd/data.py). The UAVs are the
# tables' cameras (UAV_1 … UAV_4); `rsdfm eval --protocol dhd` scores its runs as DHD does (docs/datasets.md).
# - BEV: X/Y [-50, 50] m at 0.5 m (200 × 200), DHD's LIFT.X_BOUND / Y_BOUND; short range its commented
#   [-25, 25] m window.
# - Images: 1600×900 scaled by 0.3 to 480×270 and 46 rows cut from the top (IMAGE.FINAL_DIM 224×480,
#   RESIZE_SCALE 0.3, TOP_CROP 46).
# - Classes: DHD keeps every annotation whose category holds "vehicle"; pedestrians are mapped too, for
#   detection (segmentation and prediction are of vehicles, as DHD's).
# - Visibility: DHD's (visibility_token 2–4, or seen earlier in the window; no target that first appears
#   after the present), and its repair of the GT tracks (missing keyframes filled, ≤ 1 m jitter frozen).
# - Horizons: TIME_RECEPTIVE_FIELD 3 is 2 past keyframes + the present (its labels are drawn in the frame of
#   keyframe TIME_RECEPTIVE_FIELD − 1), N_FUTURE_FRAMES 4; DHD evaluates complete windows of 7 keyframes.
base: paper
grid: {half_extent: 50.0, resolution: 0.5, short_half_extent: 25.0, z_min: 0.0, z_max: 10.0}
data:
  past_frames: 2
  future_frames: 4
  segmentation_classes: [vehicle]
  category_map: {"*vehicle*": vehicle, "human.pedestrian*": pedestrian}
  visibility: dhd
  refine_tracks: true
  image_crop: top
  crop_top: 46
model:
  encoder: {image_height: 224, image_width: 480}
