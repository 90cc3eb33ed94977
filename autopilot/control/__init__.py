"""Control: hover linearisation, LQR design, the tracking law, trajectories and feedforward."""
