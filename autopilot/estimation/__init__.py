"""State estimation from the sensor samples only (never the simulator's ground truth)."""
