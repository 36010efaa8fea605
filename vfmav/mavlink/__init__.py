"""The MAVLink edge: codec (sans-I/O), transports, telemetry, setpoints."""
