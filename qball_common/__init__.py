"""Small MAVLink helpers shared by ``sitl``, ``autopilot`` and ``gcs_tools``.

``sitl`` and ``autopilot`` never import each other; what both need on their MAVLink edge
(signing) lives here, with no dependency on either.
"""
