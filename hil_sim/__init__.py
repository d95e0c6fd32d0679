"""Simulator: bicycle dynamics, actuator and sensor models, double-precision reference controllers,
scenarios and metrics, and the virtual UNO (simavr) that runs the real firmware."""
