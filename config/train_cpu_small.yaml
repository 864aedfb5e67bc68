# Training recipe of weights/cpu-small.safetensors (two stages, 2 shared CPU cores).
# Data: .venv/bin/python bench/make_training_data.py data/train
# Run:  .venv/bin/hotfloc train config/train_cpu_small.yaml --resume \
#           --export weights/cpu-small.safetensors
# Everything not listed here is the default (config/default.yaml), incl. the cpu-small model
# and the inference preprocessing (crop 30 m, voxel 0.4 m), so training sees what the
# localiser sees.
train:
  data: [data/train/train]
  val_data: [data/train/val/mixed_2000]
  cache_dir: cache/train
  out_dir: runs/cpu-small
  seed: 7
  num_threads: 2
  max_points: 8192
  positive_radius_m: 5.0
  negative_radius_m: 20.0
  registration_radius_m: 4.0
  rerank_triplets: 3
  registration_pairs: 2
  checkpoint_every_s: 180.0
  val_queries: 32
  val_registrations: 16
  val_top_k: 10
  val_radius_m: 3.0
  stage1:
    epochs: 3
    steps_per_epoch: 60
    batch_pairs: 6
    lr: 0.0008
    warmup_steps: 10
    lr_milestones: [0.75]
  stage2:
    epochs: 3
    steps_per_epoch: 40
    batch_pairs: 4
    lr: 0.0004
    warmup_steps: 5
    lr_milestones: [0.75]
