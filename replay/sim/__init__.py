"""The point-mass simulator: the autopilot model, its MAVLink front end (pymavlink) over
UDP, the simulated clock, geodesy for the MAVLink position messages, and the fleet runner."""
