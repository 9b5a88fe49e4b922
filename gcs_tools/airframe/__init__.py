"""Airframe variants: the unknown aircraft the autopilot's nominal file does not describe exactly."""
