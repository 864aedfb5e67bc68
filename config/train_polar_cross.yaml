# Cross-source fine-tune of the polar descriptor (ground submaps against aerial ALS tiles).
# Starts from the shipped polar branch (train.polar.init_polar) and trains it on ground-ground
# pairs as before plus ground-aerial pairs: half the anchors take an aerial tile of their world
# within 30 m as positive, scored against tiles farther than 50 m.
# Data (resumable, ~40 min): bench/make_aerial_training_data.py data/aerial
#   (60 `mixed` worlds, 2 ground sessions + randomised ALS tiles every 20 m; 4 validation
#   worlds with the preset's ALS tiles every 50 m) and
#   bench/make_training_data.py data/fusion --train-seeds 3000-3011 --val-seeds ''
# Then:
#   .venv/bin/hotfloc train config/train_polar_cross.yaml --resume --export OUT.safetensors
train:
  data: [data/aerial/train, data/train/train]
  val_data: [data/train/val/mixed_2000, data/train/val/mixed_2001, data/train/val/mixed_2002,
             data/train/val/mixed_2003]
  cache_dir: cache/train
  out_dir: runs/polar_cross
  seed: 12
  num_threads: 2
  checkpoint_every_s: 120.0
  val_radius_m: 3.0
  stage1: {epochs: 0}
  stage2: {epochs: 0}
  polar:
    steps: 800
    init_from: weights/cpu-small.safetensors
    init_polar: true
    worlds_per_batch: 8
    anchors_per_world: 16
    lr: 0.0005
    warmup_steps: 50
    lr_milestones: [0.6, 0.85]
    temperature: 0.1
    positive_radius_m: 3.0
    negative_radius_m: 6.0
    val_every: 100
    fusion_data: [data/fusion/train]
    fusion_top_k: 20
    cross_source_prob: 0.5
    cross_positive_radius_m: 30.0
    cross_negative_radius_m: 50.0
    cross_weight: 1.0
    cross_val_data: [data/aerial/val]
