"""`ibvs` subcommands that talk to the autopilot or to the running companion."""
