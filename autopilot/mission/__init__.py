"""Missions on the vehicle: the item model and validation (:mod:`.items`), curve fitting
(:mod:`.curve`), timing along the curve (:mod:`.timing`), the actions flown (:mod:`.actions`),
their planning (:mod:`.planner`) and the state machine that flies them (:mod:`.executor`).
The MAVLink mission protocol is :mod:`autopilot.gcs.missions`.
"""
