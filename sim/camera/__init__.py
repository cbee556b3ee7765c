"""The stand-in's camera: renderer, raw-frame server for the companion, and its benchmark."""
