"""Identification of a real autopilot's SITL: what the companion's law feels of it.

`plan.py` the experiments as data, `driver.py` the recorder that flies them over MAVLink
(the shell), `truth.py` each SITL's true-state message, `fitting.py` the pure fits (step
response, thrust curve, stream timing), `analysis.py` a recording to the identified values,
`standin_response.py` the stand-in's own responses flown offline, `response_figure.py` a
recording against them, `overlay.py` a real SITL flight against the stand-in's. Run as
`python -m sim.identification record|analyse|figure|overlay` (docs/STANDIN.md).
"""
