"""quadpilot autopilot: estimation, LQR control, mixing and ground-station links."""
