# Recipe of the registration head in weights/cpu-small.safetensors (fingerprint 5b937f04; see
# weights/MODEL_CARD.md and docs/training.md "The registration head"). One command (first
# writes the 48 `varied` simulator worlds of train.generate that are missing, ~8 min, then
# encodes 1000 cached cross-session pairs with the frozen backbone and trains the head only,
# ~7 min on 2 cores):
#   .venv/bin/hotfloc train config/train_registration.yaml --resume --export OUT.safetensors
# It starts from the previous file (dbdb0b49), which is in git history, not in the tree:
#   mkdir -p runs && git show 88384f1:weights/cpu-small.safetensors > runs/dbdb0b49.safetensors
# Every other tensor (backbone, polar branch, MSGV, local context head) and its records are
# taken from train.registration.init_from unchanged; its seed and settings are those of the
# shipped head's run (bench/finetune_registration.py, the same fine-tune as a script).
train:
  data: [data/varied/train]
  val_data: [data/varied/val/varied_2000, data/varied/val/varied_2001, data/varied/val/varied_2002, data/varied/val/varied_2003]
  cache_dir: cache/train
  out_dir: runs/registration
  seed: 0
  num_threads: 2
  stage1: {epochs: 0}
  stage2: {epochs: 0}
  generate: {train_seeds: 1000-1047, val_worlds: true, preset: varied, sessions: 2, submaps: 50}
  registration:
    steps: 2000
    init_from: runs/dbdb0b49.safetensors
    pairs: 1000
    pair_radius_m: 4.0
    shift_m: 3.0
    lr: 0.001
    seed: 0
    val_data: [data/varied/val/varied_2000, data/varied/val/varied_2001, data/varied/val/varied_2002, data/varied/val/varied_2003]
    val_pairs: 80
    data: [
         data/varied/train/varied_1000,
         data/varied/train/varied_1001,
         data/varied/train/varied_1002,
         data/varied/train/varied_1003,
         data/varied/train/varied_1004,
         data/varied/train/varied_1005,
         data/varied/train/varied_1006,
         data/varied/train/varied_1007,
         data/varied/train/varied_1008,
         data/varied/train/varied_1009,
         data/varied/train/varied_1010,
         data/varied/train/varied_1011,
         data/varied/train/varied_1012,
         data/varied/train/varied_1013,
         data/varied/train/varied_1014,
         data/varied/train/varied_1015,
         data/varied/train/varied_1016,
         data/varied/train/varied_1017,
         data/varied/train/varied_1018,
         data/varied/train/varied_1019,
         data/varied/train/varied_1020,
         data/varied/train/varied_1021,
         data/varied/train/varied_1022,
         data/varied/train/varied_1023,
         data/varied/train/varied_1024,
         data/varied/train/varied_1025,
         data/varied/train/varied_1026,
         data/varied/train/varied_1027,
         data/varied/train/varied_1028,
         data/varied/train/varied_1029,
         data/varied/train/varied_1030,
         data/varied/train/varied_1031,
         data/varied/train/varied_1032,
         data/varied/train/varied_1033,
         data/varied/train/varied_1034,
         data/varied/train/varied_1035,
         data/varied/train/varied_1036,
         data/varied/train/varied_1037,
         data/varied/train/varied_1038,
         data/varied/train/varied_1039,
         data/varied/train/varied_1040,
         data/varied/train/varied_1041,
         data/varied/train/varied_1042,
         data/varied/train/varied_1043,
         data/varied/train/varied_1044,
         data/varied/train/varied_1045,
         data/varied/train/varied_1046,
         data/varied/train/varied_1047]
