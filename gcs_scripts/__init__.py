# gcs_scripts - ground-station programs that talk to the autopilot over its GCS link
"""Plain pymavlink programs, used exactly as a user's own script would use the autopilot.

    python -m gcs_scripts.fly_circle        fly the paper's circle and write a report
    python -m gcs_scripts.upload_mission    upload a QGC WPL 110 mission file
    python -m gcs_scripts.example_takeoff_land   a short script to copy from

`report` and `plot` are pure (arrays in, figures out); `spawn` starts and always stops
the simulator and autopilot child processes.
"""
import os

# MAVLink 2 for every script here; must be set before pymavlink's mavutil is imported.
os.environ.setdefault("MAVLINK20", "1")
