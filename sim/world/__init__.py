"""The simulated world: the true field, the robots' bodies and sensors, and what a run measures in it."""
