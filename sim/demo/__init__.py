"""`ibvs demo`: the stand-in and the companion as separate processes flying the paper's scenario.

- `flight.py`: the flight itself (processes, ports, the flight plan, failure handling),
  `run_flight(FlightSpec) -> FlightResult`; shared with the closed-loop tests (tests/e2e/).
- `analysis.py`: pure scoring of a finished flight from the logs (sim/scoring.py).
- `figures.py`: the paper's four figures (companion/plotting) plus the true 3-D trajectory.
- `command.py`: the `ibvs demo` command line.
- `bench.py`: the closed loop's real-time factor for `ibvs bench`.
"""
