# Training recipe of weights/cpu-small.safetensors (two stages, 2 shared CPU cores).
# Sized for a 2-core machine shared with ~8 other jobs (~0.15-0.5 core for training).
# Data: .venv/bin/python bench/make_training_data.py data/train
# Run:  .venv/bin/hotfloc train config/train_cpu_small.yaml --resume \
#           --export weights/cpu-small.safetensors
# Everything not listed here is the default (config/default.yaml), incl. the cpu-small model
# and the inference preprocessing (crop 30 m, voxel 0.4 m), so training sees what the
# localiser sees.
train:
  data: [data/train/train]
  val_data: [data/train/val/mixed_2000, data/train/val/mixed_2001]
  cache_dir: cache/train
  out_dir: runs/cpu-small
  seed: 7
  num_threads: 2
  max_points: 20000   # = preprocess.max_points: the stem sees log point counts, keep the density
  positive_radius_m: 5.0
  # The batch-hard triplet loss collapsed here (pinned at the 0.2 margin for 25 steps after a
  # short stage 1), so stage 2 keeps TSAP; hard triplets are still mined for the MSGV loss.
  stage2_pr_loss: tsap
  negative_radius_m: 20.0
  registration_radius_m: 4.0
  rerank_triplets: 4
  registration_pairs: 3
  checkpoint_every_s: 180.0
  val_queries: 40
  val_registrations: 16
  val_top_k: 10
  val_radius_m: 3.0
  stage1:
    epochs: 2
    steps_per_epoch: 30
    batch_pairs: 4
    lr: 0.0008
    warmup_steps: 10
    lr_milestones: [0.75]
  stage2:
    epochs: 17
    steps_per_epoch: 50
    batch_pairs: 8
    lr: 0.0004
    warmup_steps: 5
    lr_milestones: [0.75]
