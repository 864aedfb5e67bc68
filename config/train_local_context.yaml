# Recipe of the local context head in weights/cpu-small.safetensors (the keypoint features that
# SpectralGV, reranker `sgv`, matches; see weights/MODEL_CARD.md and docs/training.md).
# One command (resumable; first writes the 48 simulator worlds of train.generate that are
# missing, ~20 min, then computes every submap's keypoint contexts and trains the head only):
#   .venv/bin/hotfloc train config/train_local_context.yaml --resume \
#       --export weights/cpu-small.safetensors
# Every other tensor (backbone, polar branch, MSGV, registration head) and its training record
# are taken from train.local_context.init_from unchanged.
train:
  data: [data/local/train]
  val_data: [data/train/val/mixed_2000, data/train/val/mixed_2001, data/train/val/mixed_2002,
             data/train/val/mixed_2003]
  cache_dir: cache/train
  out_dir: runs/local_context
  seed: 13
  num_threads: 1
  checkpoint_every_s: 120.0
  val_radius_m: 3.0
  stage1: {epochs: 0}
  stage2: {epochs: 0}
  generate: {train_seeds: 1020-1067, val_worlds: true, preset: mixed, sessions: 2, submaps: 50}
  local_context:
    steps: 800
    init_from: weights/cpu-small.safetensors
    pairs: 16
    val_every: 200
