"""MAVLink transport of the stand-in: UDP/TCP links, peers, forwarding, wire faults."""
