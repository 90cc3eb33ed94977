"""The autopilot's links: to the simulator (PX4's HIL messages) and to ground stations."""
