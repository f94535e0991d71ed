"""The embedded world: SUMO cities as a nuScenes dataroot (``build``), checked by the devkit (``check``)."""
