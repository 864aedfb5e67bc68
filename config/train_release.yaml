# Release recipe: the polar descriptor, MSGV's polar fusion and SpectralGV's local context head
# of weights/cpu-small.safetensors in one command (resumable at every point; see
# weights/MODEL_CARD.md and docs/training.md "Reproduce"):
#   .venv/bin/hotfloc train config/train_release.yaml --resume --export OUT.safetensors
# It first writes the 236 simulator worlds of train.generate that are missing (~45 min), then
# caches BEV images and trains the polar branch (config/train_polar_varied.yaml's stage, on
# `varied` worlds: later sessions may carry another LiDAR), fits the fusion on the fusion
# worlds, then computes the keypoint contexts of 48 of the training worlds and trains the local
# context head (config/train_local_context.yaml's stage; the shipped head was trained on the
# `mixed` worlds of the same seeds, whose first sessions are these worlds' first sessions).
# The octree backbone, MSGV's own layers
# and the registration head come from train.polar.init_from unchanged.
train:
  data: [data/varied/train]
  val_data: [data/train/val/mixed_2000, data/train/val/mixed_2001, data/train/val/mixed_2002,
             data/train/val/mixed_2003]
  cache_dir: cache/train
  out_dir: runs/release
  seed: 11
  num_threads: 2
  checkpoint_every_s: 120.0
  val_radius_m: 3.0
  stage1: {epochs: 0}
  stage2: {epochs: 0}
  generate: {train_seeds: 1000-1219, fusion_seeds: 3000-3011, val_worlds: true,
             preset: varied, sessions: 2, submaps: 50}
  polar:
    steps: 1600
    init_from: weights/cpu-small.safetensors
    worlds_per_batch: 8
    anchors_per_world: 16
    lr: 0.002
    warmup_steps: 50
    lr_milestones: [0.6, 0.85]
    temperature: 0.1
    positive_radius_m: 3.0
    negative_radius_m: 6.0
    val_every: 200
    fusion_data: [data/varied_fusion/train]
    fusion_top_k: 20
  local_context:
    steps: 800
    pairs: 16
    val_every: 200
    data: [
           data/varied/train/varied_1020,
           data/varied/train/varied_1021,
           data/varied/train/varied_1022,
           data/varied/train/varied_1023,
           data/varied/train/varied_1024,
           data/varied/train/varied_1025,
           data/varied/train/varied_1026,
           data/varied/train/varied_1027,
           data/varied/train/varied_1028,
           data/varied/train/varied_1029,
           data/varied/train/varied_1030,
           data/varied/train/varied_1031,
           data/varied/train/varied_1032,
           data/varied/train/varied_1033,
           data/varied/train/varied_1034,
           data/varied/train/varied_1035,
           data/varied/train/varied_1036,
           data/varied/train/varied_1037,
           data/varied/train/varied_1038,
           data/varied/train/varied_1039,
           data/varied/train/varied_1040,
           data/varied/train/varied_1041,
           data/varied/train/varied_1042,
           data/varied/train/varied_1043,
           data/varied/train/varied_1044,
           data/varied/train/varied_1045,
           data/varied/train/varied_1046,
           data/varied/train/varied_1047,
           data/varied/train/varied_1048,
           data/varied/train/varied_1049,
           data/varied/train/varied_1050,
           data/varied/train/varied_1051,
           data/varied/train/varied_1052,
           data/varied/train/varied_1053,
           data/varied/train/varied_1054,
           data/varied/train/varied_1055,
           data/varied/train/varied_1056,
           data/varied/train/varied_1057,
           data/varied/train/varied_1058,
           data/varied/train/varied_1059,
           data/varied/train/varied_1060,
           data/varied/train/varied_1061,
           data/varied/train/varied_1062,
           data/varied/train/varied_1063,
           data/varied/train/varied_1064,
           data/varied/train/varied_1065,
           data/varied/train/varied_1066,
           data/varied/train/varied_1067]
