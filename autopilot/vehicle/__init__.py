"""The vehicle model shared by the autopilot and the simulator: parameters, mixer, frames."""
