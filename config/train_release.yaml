# Release recipe: the polar descriptor, MSGV's polar fusion and SpectralGV's local context head
# of weights/cpu-small.safetensors in one command (resumable at every point; see
# weights/MODEL_CARD.md and docs/training.md "Reproduce"):
#   .venv/bin/hotfloc train config/train_release.yaml --resume --export OUT.safetensors
# It first writes the 236 simulator worlds of train.generate that are missing (~45 min), then
# caches BEV images and trains the polar branch (config/train_polar.yaml's stage), fits the
# fusion on the fusion worlds, then computes the keypoint contexts of 48 of the training worlds
# and trains the local context head (config/train_local_context.yaml's stage, on the same
# worlds that recipe generates into data/local/train). The octree backbone, MSGV's own layers
# and the registration head come from train.polar.init_from unchanged.
train:
  data: [data/train/train]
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
             preset: mixed, sessions: 2, submaps: 50}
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
    fusion_data: [data/fusion/train]
    fusion_top_k: 20
  local_context:
    steps: 800
    pairs: 16
    val_every: 200
    data: [
           data/train/train/mixed_1020,
           data/train/train/mixed_1021,
           data/train/train/mixed_1022,
           data/train/train/mixed_1023,
           data/train/train/mixed_1024,
           data/train/train/mixed_1025,
           data/train/train/mixed_1026,
           data/train/train/mixed_1027,
           data/train/train/mixed_1028,
           data/train/train/mixed_1029,
           data/train/train/mixed_1030,
           data/train/train/mixed_1031,
           data/train/train/mixed_1032,
           data/train/train/mixed_1033,
           data/train/train/mixed_1034,
           data/train/train/mixed_1035,
           data/train/train/mixed_1036,
           data/train/train/mixed_1037,
           data/train/train/mixed_1038,
           data/train/train/mixed_1039,
           data/train/train/mixed_1040,
           data/train/train/mixed_1041,
           data/train/train/mixed_1042,
           data/train/train/mixed_1043,
           data/train/train/mixed_1044,
           data/train/train/mixed_1045,
           data/train/train/mixed_1046,
           data/train/train/mixed_1047,
           data/train/train/mixed_1048,
           data/train/train/mixed_1049,
           data/train/train/mixed_1050,
           data/train/train/mixed_1051,
           data/train/train/mixed_1052,
           data/train/train/mixed_1053,
           data/train/train/mixed_1054,
           data/train/train/mixed_1055,
           data/train/train/mixed_1056,
           data/train/train/mixed_1057,
           data/train/train/mixed_1058,
           data/train/train/mixed_1059,
           data/train/train/mixed_1060,
           data/train/train/mixed_1061,
           data/train/train/mixed_1062,
           data/train/train/mixed_1063,
           data/train/train/mixed_1064,
           data/train/train/mixed_1065,
           data/train/train/mixed_1066,
           data/train/train/mixed_1067]
