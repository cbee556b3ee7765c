"""MAVLink link to the autopilot: mode tables, connection, setpoint stream."""
