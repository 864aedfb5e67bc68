# Training on the Wild-Places training split, sized for one GPU (`--device cuda`).
# Point train.data / val_data / polar.fusion_data at the dataset root as distributed (the
# folder holding Venman/ and Karawatha/, docs/wild_places.md). `hotfloc train` rebuilds the
# published split from the poses (no pickle): train.data -> the first two sequences of each
# environment outside the test regions and their 30 m buffers; val_data and fusion_data -> the
# test-region submaps of those two sequences (the reference's validation set).
# Run:  hotfloc train config/train_wild_places.yaml --device cuda --resume \
#           --export weights/wild-places.safetensors
#       hotfloc reproduce wild-places /data/wild_places/data --weights \
#           weights/wild-places.safetensors --device cuda -o reproduce_wp
# Expected wall time (an estimate, not measured: no GPU was available when this recipe was
# written; the step_s column of OUT/*train_log.csv gives the real figure after a few steps):
#   - preprocessing cache, once (CPU bound, Clouds_downsampled, ~19k training submaps):
#     15-30 min; the BEV cache on top of it a few minutes;
#   - polar stage, 6000 steps of 512 BEV images: ~20-40 min;
#   - joint stages, 2 x 20 epochs x 200 steps (batches of 64 / 32 pairs): ~2-4 h.
#   Whole recipe ~3-5 h on one H100-class GPU; resumable (--resume) at any point.
# The model is the shipped cpu-small architecture (config/default.yaml), so the result is a
# drop-in replacement for weights/cpu-small.safetensors. For the paper-sized backbone, copy the
# model: section of config/model_paper.yaml here (about 4x the joint-stage time).
train:
  data: [/data/wild_places/data]
  val_data: [/data/wild_places/data]
  cache_dir: cache/wild_places
  out_dir: runs/wild_places
  device: cuda
  seed: 5
  num_threads: 8
  max_points: 20000          # = preprocess.max_points
  positive_radius_m: 5.0     # Wild-Places generate_splits/training_sets.py: positives < 5 m,
  negative_radius_m: 50.0    # negatives beyond 50 m
  registration_radius_m: 4.0
  stage2_pr_loss: tsap
  rerank_triplets: 16
  registration_pairs: 8
  checkpoint_every_s: 600.0
  val_queries: 400
  val_registrations: 64
  val_top_k: 20
  val_radius_m: 3.0          # the benchmark's retrieval threshold
  stage1:
    epochs: 20
    steps_per_epoch: 200
    batch_pairs: 64
    lr: 0.0003               # paper: Wild-Places learning rate 3e-4
    warmup_steps: 100
    lr_milestones: [0.67]    # paper: /10 after 40 of 60 epochs
  stage2:
    epochs: 20
    steps_per_epoch: 200
    batch_pairs: 32
    lr: 0.0003
    warmup_steps: 50
    lr_milestones: [0.67]
  polar:
    steps: 6000
    init_from: ''            # fresh network (model: as configured)
    worlds_per_batch: 2      # Venman and Karawatha
    anchors_per_world: 128
    lr: 0.002
    warmup_steps: 200
    lr_milestones: [0.6, 0.85]
    temperature: 0.1
    positive_radius_m: 3.0
    negative_radius_m: 6.0
    val_every: 500
    fusion_data: [/data/wild_places/data]
    fusion_top_k: 20
