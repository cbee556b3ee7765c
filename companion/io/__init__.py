"""The companion's I/O edges for cameras: the raw-frame protocol, frame sources (the stand-in's
stream and cv2.VideoCapture cameras), calibration files, and the MJPEG live view."""
