"""quadpilot simulator: the paper's nonlinear plant, motors and sensors behind PX4's simulator API."""
