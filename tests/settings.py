"""Run-config overrides shared by the tests that train the real model from the session's raster cache."""

CACHE_SPLIT = "mini_val"  # the split of the session's quick_cache (tests/conftest.py)

# the quick preset's geometry (64 px) and a model small enough to train a few steps in seconds:
# 16 training samples in batches of 8 (2 steps an epoch), 8 validation samples, 1 thread, a step a log line
TINY_TRAINING = [
    "model.width_mult=0.25",
    "model.hidden=16",
    "model.fusion_dim=16",
    "model.fusion_heads=2",
    "model.num_modes=3",
    "model.num_branch_modes=2",
    f"data.train_split={CACHE_SPLIT}",
    f"data.val_split={CACHE_SPLIT}",
    "data.max_train_samples=16",
    "data.max_val_samples=8",
    "train.batch_size=8",
    "train.threads=1",
    "train.log_every=1",
    "train.progress=false",
    "train.device=cpu",
    # not measured: channels_last=auto times the backbone, so under load two runs that must compute the
    # same could pick different memory formats (and differ in float reduction order)
    "gpu.channels_last=off",
]
