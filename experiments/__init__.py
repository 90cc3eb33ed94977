"""In-process studies that import both the simulator and the autopilot (no MAVLink)."""
