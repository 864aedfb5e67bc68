# Phase 3 of weights/cpu-small.safetensors: joint stage 2 continued from the shipped weights
# with the fine end of the backbone frozen (stem, level-0 blocks and norm: the level-0 features
# MSGV and the registration head's fine matching read stay as they are, and the backward pass
# skips the most expensive level), hard-negative batches on 54 worlds.
# Data: .venv/bin/python bench/make_training_data.py data/train --train-seeds 1000-1053 \
#           --val-seeds 2000-2003
# Run:  .venv/bin/hotfloc train config/train_cpu_small_phase3.yaml \
#           --init-from weights/cpu-small.safetensors --start-stage 2 --max-minutes 80
#       (resume an interrupted run with --resume instead of --init-from)
train:
  data: [data/train/train]
  val_data: [data/train/val/mixed_2000, data/train/val/mixed_2001, data/train/val/mixed_2002,
             data/train/val/mixed_2003]
  cache_dir: cache/train
  out_dir: runs/cpu-small-phase3
  seed: 9
  num_threads: 2
  max_points: 20000
  freeze: [backbone.stem, backbone.level0_cpe, backbone.level0_blocks, backbone.out_norms.0]
  positive_radius_m: 5.0
  negative_radius_m: 10.0
  hard_negative_batches: true
  stage2_pr_loss: tsap
  registration_radius_m: 4.0
  rerank_triplets: 0
  lambda_rr: 0.0       # MSGV is fine-tuned afterwards on the final backbone (bench/finetune_msgv.py)
  registration_pairs: 3
  checkpoint_every_s: 180.0
  val_queries: 160
  val_registrations: 40
  val_top_k: 10
  val_radius_m: 3.0
  stage1:
    epochs: 0
  stage2:
    epochs: 20
    steps_per_epoch: 100
    batch_pairs: 8
    lr: 0.0002
    warmup_steps: 20
    lr_milestones: [0.8]
