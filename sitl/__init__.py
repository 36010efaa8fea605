"""The built-in MAVLink unicycle SITL and distance-sensor simulator (see ``sitl.__main__``)."""
