# hilwire - the wire format of the simulator link, shared by sitl and the autopilot
"""MAVLink 2 framing for the hot HIL messages, without pymavlink on the hot path.

Both processes import this package and neither imports the other's internals.
pymavlink stays for everything else (the ground-station links, the rare messages).
``codec`` frames the messages (a datagram at a time), ``stream`` parses a byte stream
(a serial port), ``serial_port`` opens one (pyserial), ``budget`` says what the link
sends each way and which baud carries it, ``hosts`` which addresses stay on this machine.
"""
from hilwire.codec import (  # noqa: F401  (the package's API)
    BATTERY_STATUS,
    HEARTBEAT,
    HIL_ACTUATOR_CONTROLS,
    HIL_GPS,
    HIL_SENSOR,
    HIL_STATE_QUATERNION,
    TIMESYNC,
    BatteryStatus,
    Decoder,
    Encoder,
    Heartbeat,
    HilActuatorControls,
    HilGps,
    HilSensor,
    HilStateQuaternion,
    Timesync,
    crc16,
)
from hilwire.stream import StreamDecoder  # noqa: F401

__all__ = [
    "BATTERY_STATUS", "HEARTBEAT", "HIL_ACTUATOR_CONTROLS", "HIL_GPS", "HIL_SENSOR",
    "HIL_STATE_QUATERNION", "TIMESYNC", "BatteryStatus", "Decoder", "Encoder", "Heartbeat",
    "HilActuatorControls", "HilGps", "HilSensor", "HilStateQuaternion", "StreamDecoder",
    "Timesync", "crc16",
]
