"""What the companion and the stand-in agree on over the wire, as pure code both import: the
lockstep protocol (`lockstep.py`, docs/LOCKSTEP.md). Nothing here does I/O or depends on
either program."""
