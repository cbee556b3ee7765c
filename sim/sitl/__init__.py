"""`ibvs demo --autopilot ardupilot-sitl|px4-sitl`: the scenario flown against a real
autopilot's software-in-the-loop build (docs/SITL.md).

- `launch.py`: which SITL, its command line, environment, working folder and ports.
- `params.py`: the parameters each SITL is given (deploy/README.md §2).
- `true_state.py`: the simulator's true state (SIM_STATE, HIL_STATE_QUATERNION) in the
  pattern frame (pure).
- `truth_csv.py`: that state as the stand-in's truth.csv, for the same scoring.
- `peer.py`: the demo's own link to the SITL: the flight plan's telemetry, the pilot.
- `flight.py`: one flight, with the stand-in demo's plan and scoring (sim/demo/).
"""
