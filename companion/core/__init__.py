"""The pure control core: camera model, image features, flow, adaptive law, actuation, the
servo task and its estimators.

Nothing in this package does I/O, reads clocks or keeps globals: numbers in, numbers out.
"""
