"""Shared core of the morphing-aircraft SITL.

The longitudinal equations of motion, the airframe data loader, trim and
linearization, and the sim-link wire contract. The plant (truth) and the
autopilot (its design model) both use this code, each with its own airframe
file, so the autopilot never imports :mod:`sitl_plant`.
"""
