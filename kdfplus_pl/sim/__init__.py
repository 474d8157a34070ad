"""The LiDAR simulator behind the embedded benchmark: worlds, sensors, ray casting."""
