"""`ibvs demo`: the stand-in and the companion as separate processes flying the paper's scenario.

- `flight.py`: `run_flight(FlightSpec) -> FlightResult`, composing the parts below; shared
  with the closed-loop tests (tests/e2e/) and the sweep.
- `spec.py`: what a flight is asked to do (FlightSpec, PlanEvent), how it went (FlightResult).
- `ports.py`: the loopback ports (PX4 SITL's layout when free).
- `flight_config.py`: the one TOML file both processes read.
- `processes.py`: the two programs as child processes, by PID; waiting for the frame server.
- `orchestrator.py`: the lockstep peer on the stand-in's GCS link (acknowledges ticks).
- `telemetry.py`: what that link shows of the vehicle, on simulated time.
- `plan.py`: the flight plan's state machine; `plan_commands.py`: its commands to the
  companion (companion/client.py in a worker thread); `probe.py`: when a command has reached
  the companion, so it lands at a fixed tick.
- `analysis.py`: pure scoring of a finished flight from the logs (sim/scoring.py).
- `figures.py`: the paper's four figures (companion/plotting) plus the true 3-D trajectory.
- `command.py`: the `ibvs demo` command line.
- `bench.py`: the closed loop's real-time factor for `ibvs bench`.

Against a real autopilot's SITL (`FlightSpec.autopilot`), `run_flight` hands over to
sim/sitl/flight.py, which flies the same plan and scores with `finish_flight`.
"""
