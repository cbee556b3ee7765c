"""JSBSim aircraft definitions owned by the project (data files, loaded by sim.physics)."""
