"""Launching and flights: the one package that wires the simulator and the autopilot together."""
