"""Simulated TDCR rig: physics, motors, rendering; the world the fake devices are views of."""
