"""Launching SITL: the plant, autopilot and learner as children, the demo and the open-loop flight."""
