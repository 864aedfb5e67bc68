"""hotfloc_core: the HOTFLoc++ localisation algorithm (no ROS imports)."""

__version__ = '0.1.0'
