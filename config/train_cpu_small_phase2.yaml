# Phase 2 of weights/cpu-small.safetensors: joint stage 2 continued from the phase-1 export
# (config/train_cpu_small.yaml) on 3.9x more worlds (mixed seeds 1000-1053), 2 CPU cores.
# Data: .venv/bin/python bench/make_training_data.py data/train --train-seeds 1000-1053 \
#           --val-seeds 2000-2003
# Run:  .venv/bin/hotfloc train config/train_cpu_small_phase2.yaml \
#           --init-from weights/cpu-small.safetensors --start-stage 2 --max-minutes 80 \
#           --export weights/cpu-small.safetensors
#       (resume an interrupted run with --resume instead of --init-from)
train:
  data: [data/train/train]
  val_data: [data/train/val/mixed_2000, data/train/val/mixed_2001, data/train/val/mixed_2002,
             data/train/val/mixed_2003]
  cache_dir: cache/train
  out_dir: runs/cpu-small-phase2
  seed: 8
  num_threads: 2
  max_points: 20000
  # Hard negatives: each batch packs a world's anchors just beyond negative_radius_m, so the
  # PR loss has to tell apart places 7-10 m apart (phase 1 ignored everything within 20 m and
  # its descriptor could not separate neighbouring places, even within one session).
  positive_radius_m: 4.0
  negative_radius_m: 7.0
  hard_negative_batches: true
  stage2_pr_loss: tsap
  registration_radius_m: 4.0
  rerank_triplets: 4
  registration_pairs: 3
  checkpoint_every_s: 180.0
  val_queries: 80
  val_registrations: 16
  val_top_k: 10
  val_radius_m: 3.0
  stage1:
    epochs: 0
  stage2:
    epochs: 24
    steps_per_epoch: 50
    batch_pairs: 8
    lr: 0.0004
    warmup_steps: 10
    lr_milestones: [0.8]
