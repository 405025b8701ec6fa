"""Launching and flights: the one package that wires the simulator and the autopilot together
(process pairs, the main job, in-process flights) and the test harness for users' own SITL
tests (:mod:`qball_flights.harness`, :mod:`qball_flights.waits`, the pytest plugin
:mod:`qball_flights.pytest_plugin`)."""
