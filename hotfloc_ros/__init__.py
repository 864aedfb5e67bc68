"""hotfloc_ros: thin ROS 2 adapters around hotfloc_core."""
