# Paper-sized HOTFLoc++ model (CS-Wild-Places configuration of the reference implementation):
# octree depth 7 with two stem downsamples -> levels at depths 5 / 4 / 3, channels 96 / 192 / 96,
# 4 OctFormer blocks + 10 HOTFormer blocks, 64-token windows, 27-tap CPE. About 13 M backbone +
# pooling parameters; far too slow for the CPU target (see docs/performance.md), kept for GPUs.
# Load with `load_config('config/model_paper.yaml')`; keys not given keep their defaults.
model:
  name: paper
  backbone:
    coordinates: cartesian
    octree_depth: 7
    stem_down: 2
    channels: [96, 192, 96]
    num_heads: [6, 12, 6]
    num_blocks: [4, 10]
    patch_size: 64
    dilation: 4
    mlp_ratio: 4.0
    drop_path: 0.5
    cpe_taps: 27
  pooling:
    pooled_tokens: [48, 16]
    global_dim: 256
    mixer_depth: 4
