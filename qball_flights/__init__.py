"""Launching stacks and flying them: the test harness for users' own SITL tests
(:mod:`qball_flights.harness`, :mod:`qball_flights.waits`, the pytest plugin
:mod:`qball_flights.pytest_plugin`)."""
