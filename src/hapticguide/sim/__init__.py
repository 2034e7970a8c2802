"""The simulated robotic-guide recorder: physics, sensors, depth rendering, MCAP writing."""
