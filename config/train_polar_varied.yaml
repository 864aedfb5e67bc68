# The polar descriptor and MSGV's polar fusion trained on `varied` worlds: the `mixed` world of
# each seed, whose second session carries another LiDAR (model, mount, noise; 60 % of the
# worlds) and another accumulation window (40 %), so that positives cross sensors as a map
# built with one robot and queried with another does (docs/training.md "Cross-sensor worlds").
# One command (resumable; first writes the 232 simulator worlds of train.generate that are
# missing, ~40 min on one core, then caches BEV images and trains):
#   .venv/bin/hotfloc train config/train_polar_varied.yaml --resume --export OUT.safetensors
# (bench/make_training_data.py DIR --preset varied writes the same worlds on its own.)
# Everything else as config/train_polar.yaml.
train:
  data: [data/varied/train]
  val_data: [data/train/val/mixed_2000, data/train/val/mixed_2001, data/train/val/mixed_2002,
             data/train/val/mixed_2003]
  cache_dir: cache/train
  out_dir: runs/polar_varied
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
