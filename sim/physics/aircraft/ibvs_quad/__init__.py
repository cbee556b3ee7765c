"""The stand-in quad: ibvs_quad.xml (JSBSim layout aircraft/<name>/<name>.xml)."""
