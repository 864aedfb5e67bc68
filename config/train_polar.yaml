# Recipe of the polar descriptor in weights/cpu-small.safetensors (see weights/MODEL_CARD.md).
# One command (resumable; first writes the 236 simulator worlds of train.generate that are
# missing, ~45 min, then caches BEV images and trains):
#   .venv/bin/hotfloc train config/train_polar.yaml --resume \
#       --export weights/cpu-small.safetensors
# (bench/make_training_data.py writes the same worlds on its own.)
# Trains only model.polar (the yaw-invariant global descriptor) on cached polar BEV images, then
# fits MSGV's polar fusion on the fusion worlds; the octree backbone, MSGV's own layers and the
# registration head are taken from train.polar.init_from unchanged.
train:
  data: [data/train/train]
  val_data: [data/train/val/mixed_2000, data/train/val/mixed_2001, data/train/val/mixed_2002,
             data/train/val/mixed_2003]
  cache_dir: cache/train
  out_dir: runs/polar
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
